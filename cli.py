"""Thin launcher so the CLI works from a checkout: ``python cli.py --help``."""

from crowdlens.cli import main

if __name__ == "__main__":
    main()
