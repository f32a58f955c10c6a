"""gevrm: GEVRM (ICLR 2025) end to end, from robot datasets to perturbation-robust evaluation."""

__version__ = "0.1.0"
