"""ops: monitor, control, fault injection, experiments, plots, benchmarks, export."""
