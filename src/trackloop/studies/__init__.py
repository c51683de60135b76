"""Studies: Table 2 presets, the batched engine, metrics, reports and benchmarks."""
