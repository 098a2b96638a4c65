"""analysis: the paper's experiments, the reproduction study, the results page and every figure."""
