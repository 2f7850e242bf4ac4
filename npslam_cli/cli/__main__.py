"""`python -m npslam_cli.cli ...`: the npslam command."""

from npslam_cli.cli import entry

entry()
