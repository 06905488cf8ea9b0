"""A warm spare (``navistar spare``, kept ready by deploy.supervisor.SparePool): a process that has imported
torch, TorchRL and every role's code, and waits for the one line that says which role to become, so that a
killed role serves again in about a second instead of spending its imports.
"""

from __future__ import annotations

import json
import os
import sys
import time

from runtime.config import ConfigError


def wait_for_role() -> list[str] | None:
    """Import what every role needs, then read the order ``{"argv": ..., "env": ..., "log": ...}`` from stdin and
    take it on: stdout and stderr to the role's log, stdin closed, the role's environment. Returns the role's
    command line after ``navistar`` (run it with navistar.cli.main); None at EOF: the spare was not needed.
    ConfigError: the order is not a role's command line."""
    started = time.monotonic()
    import tensordict  # noqa: F401 - the seconds a restarted role would otherwise spend importing
    import torch  # noqa: F401
    import torchrl  # noqa: F401

    import actors.main  # noqa: F401
    import learner.main  # noqa: F401
    import replay.main  # noqa: F401
    import reward_model.server
    import reward_model.service  # noqa: F401

    print(f"spare {os.getpid()} ready (imports took {time.monotonic() - started:.1f} s)", flush=True)
    line = sys.stdin.readline()
    if not line:
        return None
    order = json.loads(line)
    argv, env, log_path = order["argv"], order["env"], order["log"]
    prefix = [sys.executable, "-m", "navistar.cli"]
    if argv[:3] != prefix or not isinstance(env, dict) or not isinstance(log_path, str):
        raise ConfigError(f"not a role command line: {argv!r}")  # main prints it as "navistar spare: error: ..."
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.environ.update({str(k): str(v) for k, v in env.items()})
    return argv[3:]
