"""``python -m rqd.runtime.child MODULE [ARGS...]``: ``python -m MODULE ARGS...`` tied to the
process that started it (:func:`rqd.runtime.procs.spawn`): it gets SIGTERM when that parent
dies, however it dies, and SIGKILL with its process group if it is still running
:data:`rqd.runtime.procs.ORPHAN_GRACE` seconds later. The module runs in this interpreter
(no second process), as ``__main__``, with ``sys.argv`` as ``-m`` would set it."""

from __future__ import annotations

import runpy
import sys

from rqd.runtime.procs import tie_to_parent


def main() -> None:
    """Tie this process to its parent, then run the module."""
    if len(sys.argv) < 2 or sys.argv[1].startswith("-"):
        print("usage: python -m rqd.runtime.child MODULE [ARGS...]", file=sys.stderr)
        sys.exit(2)
    tie_to_parent()
    module = sys.argv[1]
    sys.argv = [sys.argv[0], *sys.argv[2:]]  # run_module puts the module's path first
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
