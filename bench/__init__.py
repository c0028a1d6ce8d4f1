"""Benchmarks, the speed-against-error report and research tools; `hybrid-impulse bench` loads them."""
