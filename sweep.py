"""Entry point of `python -m sweep` (the machinery lives in `sweeps/`)."""

from sweeps.cli import main

if __name__ == "__main__":
    main()
