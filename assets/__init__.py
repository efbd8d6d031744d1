"""The web app's assets, installed as the package data ``rhalc_viz.assets`` (see pyproject.toml)."""
