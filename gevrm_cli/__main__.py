"""``python -m gevrm_cli ...`` is the same as the ``gevrm`` command."""

from gevrm_cli.cli.app import main

if __name__ == "__main__":
    main()
