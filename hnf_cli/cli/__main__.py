"""``python -m hnf_cli.cli``: the ``hnf`` command."""

from hnf_cli.cli.app import main

if __name__ == "__main__":
    raise SystemExit(main())
