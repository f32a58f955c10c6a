"""Neural networks of gevrm: pure nn.Modules built from config dataclasses (no I/O)."""
