"""Tests of the forcewatch command line, packaging and end-to-end walkthroughs."""
