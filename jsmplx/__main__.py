"""``python -m jsmplx``: the same command line as the ``jsmplx`` console script."""

from ._cli import run

if __name__ == "__main__":
    run()
