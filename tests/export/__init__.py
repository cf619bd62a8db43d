"""Tests of bundle building, the runtime and calibration (export/)."""
