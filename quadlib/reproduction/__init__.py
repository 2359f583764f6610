"""The reproduction machinery: choices, metrics, plots, tables, the comparison report, the notebook
pipeline and the benchmark."""
