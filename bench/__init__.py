"""
Benchmark scripts that print the figures quoted in the docs.

Run each from the repository root as ``python -m bench.<script>`` after
``. scripts/env.sh``.
"""
