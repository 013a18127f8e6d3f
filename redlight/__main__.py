"""`python -m redlight` is the same CLI as the `redlight` console script."""

from redlight.cli import main

if __name__ == "__main__":
    main()
