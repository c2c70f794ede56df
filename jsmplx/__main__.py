"""``python -m jsmplx``: the same command line as the ``jsmplx`` console script."""

from ._cli import main

if __name__ == "__main__":
    raise SystemExit(main())
