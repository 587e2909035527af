"""Test fixtures and oracles shared by the test modules (and the benchmarks): not part of any
installed package. ``test/conftest.py`` puts ``test/`` on ``sys.path`` so that tests import
them as ``support.<module>``."""
