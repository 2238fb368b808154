"""Helpers the tests share: processes, bounded waits, network namespaces, certificates, weights.

`conftest.py` holds the fixtures; everything else the tests import lives here.
"""
