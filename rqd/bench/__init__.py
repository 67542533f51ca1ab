"""Benchmarks run by ``rqd bench``: they print figures, they never assert timings."""
