"""The embedded CALVIN-like benchmark: pybullet env (`env`), scenes A-D (`scene`), CALVIN's task oracle
(`tasks`), scripted experts (`expert`), their success measurement (`measure`), play-data collection in
CALVIN's on-disk format (`collect`, `play`) and task instructions (`lang`).

Submodules are imported explicitly (``from gevrm_cli.sim.env import TabletopEnv``) so that importing
this package does not load pybullet.
"""
