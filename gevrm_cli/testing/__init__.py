"""Sample datasets made in code, for the tests and the bench/ scripts (no command imports this package).

* `calvin`: a CALVIN training split in CALVIN's on-disk format (``python -m gevrm_cli.testing.calvin OUT``).
* `bridge`: raw and RLDS BridgeData V2 folders.
"""
