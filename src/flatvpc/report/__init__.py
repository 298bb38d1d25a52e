"""Report layer: metrics, tables, benchmarks and figures."""
