"""Entry point: `python app.py` runs the same CLI as the `rhalc-viz` console script."""

from rhalc_viz.cli import main

if __name__ == "__main__":
    main()
