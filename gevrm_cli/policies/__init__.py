"""Policies as packages, one folder each (LeRobot's ``policies/<name>/``): configuration, networks,
the closed-loop agent the evaluator runs, and a factory that builds and loads them.

A policy package may import ``models/`` (building blocks), ``data/`` and the checkpoint format, but
never ``sim/`` or ``evaluation/``: whatever needs the simulator (oracle goals) is passed in.
"""
