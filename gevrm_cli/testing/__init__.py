"""Sample datasets made in code, for the tests and the bench/ scripts (no command imports this package,
and pyproject.toml leaves it out of the wheel; a checkout and its editable install have it).

* `calvin`: a CALVIN training split in CALVIN's on-disk format (``python -m gevrm_cli.testing.calvin OUT``).
* `bridge`: raw and RLDS BridgeData V2 folders.
* `t5`: a tiny T5 encoder folder with DeepFloyd/t5-v1_1-xxl's config fields and state-dict names.
* `opensora`: a tiny OpenSora-VAE-v1.2-style folder (published state-dict names, hub config.json).
"""
