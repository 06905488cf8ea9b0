"""Labelling a running reward model's preference queries yourself (``navistar label``): one person in the
terminal (reward_model/labeller.py), or several at once on a web page (``--web``, reward_model/web.py), each a
preference source of the run.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from runtime.config import ConfigError

if TYPE_CHECKING:
    from runtime.session import ZenohConfig


def label_in_terminal(run_id: str, zcfg: ZenohConfig, source_id: str, out: str, gif: bool = False,
                      find_run_s: float = 60.0) -> int:
    """Show each query's segments as OUT/<query>.png (and a GIF with ``gif``) and read the label from stdin."""
    from protocol import Keys
    from reward_model.labeller import run_labeller

    accepted = run_labeller(Keys(run_id), zcfg, source_id, out, gif=gif, find_run_s=find_run_s)
    print(f"{accepted} labels stored")
    return 0


def label_on_the_web(run_id: str, zcfg: ZenohConfig, source_id: str, web: str, out: str, *,
                     labellers: list[str], accounts: str | None = None, tls_cert: str | None = None,
                     tls_key: str | None = None, run_config: str | None = None, share: float = 0.2,
                     find_run_s: float = 60.0) -> int:
    """Serve the labelling page at ``web`` (HOST:PORT) to the people of ``labellers``: HTTPS beyond loopback (a
    self-signed certificate in OUT/tls unless ``tls_cert``/``tls_key``), each with a token (``accounts``,
    default OUT/labellers.json); ``share`` of the labelled queries go to a second person too."""
    from protocol import Keys
    from reward_model.web import load_accounts, serve_web_labeller
    from runtime.node import Node

    keys = Keys(run_id)
    host, _, port = web.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--web: {web!r} must be HOST:PORT, e.g. 127.0.0.1:8765")
    host = host.strip("[]")
    loopback = host in ("127.0.0.1", "localhost", "::1")
    if bool(tls_cert) != bool(tls_key):
        raise ConfigError("--tls-cert/--tls-key: give both (the page's certificate and its key) or neither")
    tls = (tls_cert, tls_key) if tls_cert else None
    if tls is None and not loopback:  # tokens and labels must not cross a network in clear text
        from deploy.credentials import web_certificate

        tls = tuple(str(p) for p in web_certificate(Path(out) / "tls", host))
        print(f"HTTPS with a self-signed certificate made in {Path(out) / 'tls'} (give your own with "
              "--tls-cert/--tls-key); browsers ask once to trust it")
    accounts_path = Path(accounts) if accounts else Path(out) / "labellers.json"
    try:
        people = load_accounts(accounts_path, labellers)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if not 0 <= share <= 1:
        raise ConfigError(f"--share: must be in [0, 1], got {share}")
    env_cfg = None
    if run_config:
        from navistar.training import TrainConfig

        env_cfg = TrainConfig.load(run_config).env
    node = Node("source", source_id, keys, zcfg)
    scheme = "https" if tls else "http"
    shown = f"[{host}]" if ":" in host else host
    for name, token in people.items():
        print(f"{name}: {scheme}://{shown}:{port}/login?token={token}")
    print(f"accounts (tokens) in {accounts_path}; Ctrl-C stops", flush=True)
    try:
        accepted = serve_web_labeller(node, source_id, people, host, int(port), env_cfg, tls, share,
                                      find_run_s=find_run_s)
    finally:
        node.close()
    print(f"{accepted} labels stored")
    return 0
