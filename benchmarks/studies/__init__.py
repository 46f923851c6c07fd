"""Experiments behind the README's findings: ``python -m orthoskill_bench.studies.<script>``."""
