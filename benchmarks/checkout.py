"""Child processes that run the package of another checkout: a benchmark's baseline.

A baseline is a ``git worktree`` of an earlier commit (``git worktree add /tmp/base
COMMIT``); its child process puts that tree first on the path and runs from it, so that it
imports the baseline's package, not this one's (an editable install would otherwise win).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def checkout_env(root: Path | None, **extra: str) -> tuple[dict, str]:
    """``(env, cwd)`` for a child process that imports the package of the checkout
    ``root`` (this one's when None), with the environment variables ``extra`` set."""
    env = {**os.environ, **extra}
    if root is None:
        return env, str(ROOT)
    return {**env, "PYTHONPATH": str(root)}, str(root)


def child_json(code: str, args, root: Path | None = None) -> dict:
    """Run ``python -c code *args`` on the package of the checkout ``root``
    (:func:`checkout_env`) and return the JSON object its last line of output prints."""
    env, cwd = checkout_env(root)
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                         text=True, env=env, cwd=cwd, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])
