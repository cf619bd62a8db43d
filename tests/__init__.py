"""forcewatch tests (a package, so tests can import tests.synthetic)."""
