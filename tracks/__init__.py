"""The shipped tracks, installed as the package data ``rhalc_viz.tracks`` (see pyproject.toml).

``rhalc_viz.track.available_tracks()`` lists them and ``Track.from_name`` loads one by its name.
"""
