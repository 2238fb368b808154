"""quadnav benchmarks: `python -m bench` runs them all, one JSON object per line.

Every benchmark measures its figure *and* its reference in the same run on the same machine,
and prints `{"name", "value", "unit", "reference", "ratio"}`; `ratio` says how far the figure is
from its reference in the direction the benchmark's docstring states.
"""
