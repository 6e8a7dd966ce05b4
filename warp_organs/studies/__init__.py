"""Studies: harnesses that drive the pipeline many times (fuzzing the readers); used by
``benchmarks/`` and by the tests."""
