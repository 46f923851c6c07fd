"""Speed and memory of the plugin: ``python -m orthoskill_bench.perf.<script> --out benchmarks/results/<name>.json``."""
