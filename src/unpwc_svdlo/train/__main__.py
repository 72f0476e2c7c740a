"""``python -m unpwc_svdlo.train``: the ``unpwc-svdlo train`` command itself (its options,
messages and exit codes), for launchers that start a module, such as torchrun:

    torchrun --nproc_per_node 2 -m unpwc_svdlo.train --config configs/lite.json \\
        --data ROOT --train-seqs 00,01 --val-seqs 07 --out runs/lite

Under torchrun every process runs the command; only the first (``RANK`` 0) prints the
run folder.
"""

from __future__ import annotations

import sys

PROG = "python -m unpwc_svdlo.train"


def main(argv: list[str] | None = None) -> int:
    """Run ``unpwc-svdlo train`` on ``argv`` (default: the command line's arguments) and
    return its exit code: 0 done, 1 an error (one ``error:`` line), 2 a bad option."""
    import typer

    from unpwc_svdlo.cli import app

    command = typer.main.get_command(app).commands["train"]
    try:
        command.main(args=sys.argv[1:] if argv is None else [str(a) for a in argv],
                     prog_name=PROG)
    except SystemExit as done:
        return done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
