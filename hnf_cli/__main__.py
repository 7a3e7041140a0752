"""``python -m hnf_cli``: the ``hnf`` command (same entry point as the console script)."""

from hnf_cli.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
