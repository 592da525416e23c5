"""Allow ``python -m railsight``."""

from railsight.cli import main

if __name__ == "__main__":
    main()
