"""`python -m forcewatch` runs the command line."""

from forcewatch.cli import main

main()
