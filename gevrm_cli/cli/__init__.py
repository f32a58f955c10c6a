"""The thin command-line layer: parse options, build a stage config, call the stage, render."""
