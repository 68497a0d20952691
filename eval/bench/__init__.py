"""Benchmarks: each prints its numbers (docs/benchmarks.md keeps the latest run of each)."""

__all__ = ["bench_bags", "bench_bandwidth", "bench_clear", "bench_fleet", "bench_fusion", "bench_gpu",
           "bench_render", "bench_throughput", "bench_topics"]
