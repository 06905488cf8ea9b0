"""The web labeller: people label in a browser (``navistar label --web``).

One process joins the run as one preference source (its Zenoh credentials, e.g. ``source.human-0``) and serves a
page (Starlette on uvicorn) to several people, each logging in with their own token. For each person it keeps
the query on screen and the next one, fetched from the reward model while they decide. The page draws both
segments side by side, animated in a canvas from the query's scene (:func:`query_scene`: robot with trail and
FOV, the humans it saw, goal; the elements and colours of :mod:`crowd_env.render`). Every label goes to the
reward model like any source's, with the person's name as ``labeller``: it is stored as
``<person>@<source id>``. Each fetch hands out a query no one else holds, so two people never get the same query
from the reward model; a share of the labelled ones (``share``) is shown to someone else too, whose label comes
back as a second opinion (agreement between people).

Nobody stalls anything: a person holds at most two queries; one not answered within ``expires_in`` is dropped
here and re-offered by the reward model to whoever asks next; a person who held a query ``idle_after_s`` without
answering gets no new work fetched until they answer or touch the page (an open tab that only polls is not a person
at work; waiting for a first query is not idling); the reward model trains on time without them
(``reward.round_deadline_s``).

HTTP surface (JSON unless said): ``GET /`` the page (a login form without a session); ``GET /login?token=`` or
``POST /login`` (form ``token``) sets an HttpOnly, SameSite=Strict session cookie (Secure over HTTPS);
``GET /api/queue`` the person's current and next query, the run's figures (``?active=1``: the person used the page
since the last poll); ``POST /api/label``
``{"query_id", "label"}`` the reward model's acknowledgement (after its durable write) and the new queue;
``GET /scene/<query_id>.json`` a query's scene (only to a person it was shown to). Bad requests get 400/401/404
with ``{"error": "<what was wrong>"}``.
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import secrets
import threading
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol import Message
from reward_model.labeller import KEYS, reconstruct, summary, summary_text
from reward_model.sources import PreferenceClient
from runtime.node import Node

log = logging.getLogger("navistar.web")

LABELS = tuple(KEYS.values())  # left right equal skip
SESSION_COOKIE = "navistar_session"


@dataclass
class Prepared:
    """A query ready to show: its meta, summaries and its scene (JSON bytes)."""

    query_id: str
    offer: int
    deadline: float  # monotonic s: after this the reward model may hand it to someone else
    labels: int
    budget: int
    summaries: tuple[str, str]
    scene: bytes
    shared_from: str = ""  # a second opinion: who labelled it first

    def view(self, now: float) -> dict:
        remaining = math.inf if self.shared_from else max(self.deadline - now, 0.0)
        return {"query_id": self.query_id, "scene": f"/scene/{self.query_id}.json", "offer": self.offer,
                "expires_in_s": None if self.shared_from else round(remaining, 1), "labels": self.labels,
                "budget": self.budget, "left": self.summaries[0], "right": self.summaries[1],
                "second_opinion": bool(self.shared_from)}


@dataclass
class Person:
    name: str
    current: Prepared | None = None
    next: Prepared | None = None
    held: dict[str, Prepared] = field(default_factory=dict)  # query id -> what this person was shown lately
    last_seen: float = 0.0  # any request (the page polls while it is open)
    # When this person was last given work they have not answered since (None: nothing waits on them). Only the
    # time spent holding an unanswered query counts as idle: waiting for a first query, however long, does not.
    holding_since: float | None = None
    accepted: int = 0
    refused: int = 0

    def at_work(self, now: float, idle_after_s: float) -> bool:
        """Whether new work is fetched for this person: not if they held a query ``idle_after_s`` unanswered (a
        tab left open only polls), until they answer or touch the page again."""
        return self.holding_since is None or now - self.holding_since < idle_after_s

    def active(self, now: float) -> None:
        """They answered, logged in or used the page: the idle clock restarts on what they still hold."""
        self.holding_since = now if self.current is not None or self.next is not None else None

    def given(self, now: float) -> None:
        """They were given a query: the idle clock starts if nothing was waiting on them."""
        if self.holding_since is None:
            self.holding_since = now


def load_accounts(path: Path, names: list[str]) -> dict[str, str]:
    """``{person: token}`` from ``path`` (JSON, mode 0600), with a new random token for each of ``names`` not
    in it yet (written back); ValueError naming what is wrong with the file or a name."""
    from protocol.schemas import is_id

    accounts: dict[str, str] = {}
    if path.exists():
        try:
            accounts = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"accounts file {path}: not JSON ({err})") from None
        if not isinstance(accounts, dict) or not all(isinstance(k, str) and isinstance(v, str) and len(v) >= 16
                                                     for k, v in accounts.items()):
            raise ValueError(f"accounts file {path}: must be a JSON object of name -> token (>= 16 characters)")
    for name in names:
        if not is_id(name):
            raise ValueError(f"--labellers: {name!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
        accounts.setdefault(name, secrets.token_urlsafe(18))
    bad = [name for name in accounts if not is_id(name)]
    if bad:
        raise ValueError(f"accounts file {path}: name {bad[0]!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    if not accounts:
        raise ValueError("no labellers: name them with --labellers NAME ... (their tokens are written to the "
                         f"accounts file {path})")
    from runtime.files import atomic_write_text

    atomic_write_text(path, json.dumps(accounts, indent=1), mode=0o600)
    return accounts


def segment_frames(arrays: Mapping[str, np.ndarray], time_step: float) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """One side of a query as the renderer's frames (in the frame of the segment's first step), its goal and the
    humans' radii: only the humans the robot saw at each step are known, so only they are drawn."""
    rec = reconstruct(arrays, time_step)
    robot = np.asarray(arrays["robot"], np.float64)
    agents = np.asarray(arrays["agents"], np.float64)[:, -1]
    radius = np.nan_to_num(agents[:, 1:, 4].max(axis=0), nan=0.3)
    radius = np.where(radius > 0, radius, 0.3)
    frames = []
    for t in range(len(robot)):
        to_goal = rec["goal"] - rec["robot"][t]
        theta = np.arctan2(to_goal[1], to_goal[0]) - np.arctan2(robot[t, 1], robot[t, 0])
        heading = np.arctan2(robot[t, 7], robot[t, 6]) + theta
        seen = ~np.isnan(rec["humans"][t, :, 0])
        frames.append({"robot_pos": rec["robot"][t], "robot_heading": float(heading),
                       "human_pos": np.where(seen[:, None], rec["humans"][t], 1e6), "visible": seen,
                       "time": t * time_step})
    return frames, rec["goal"], radius


def query_scene(query: Message, env_cfg) -> dict:
    """Both segments of ``query`` as the page draws them (a canvas, stepping in sync, in real time): per side its
    frames (robot position and heading, the humans seen at that step, ``None`` for the others, time), goal and
    humans' radii; one square view around everything, the robot's radius and FOV. The same elements and colours
    as :mod:`crowd_env.render` (the ``render`` command's GIFs); drawn in the browser because matplotlib took
    1-4 s per clip here, seconds more while training shares the CPU, and the next query waited on it."""
    dt = float(query.meta["time_step"])
    sides, points = [], []
    for side in (0, 1):
        arrays = {k: np.asarray(v[side]) for k, v in query.arrays.items()}
        k = max(int((np.asarray(arrays["valid"]) != 0).sum()), 1)
        frames, goal, radius = segment_frames({n: v[:k] for n, v in arrays.items()}, dt)
        points += [goal, *(f["robot_pos"] for f in frames), *(h for f in frames for h in f["human_pos"][f["visible"]])]
        sides.append({"goal": _rounded(goal), "radius": _rounded(radius), "frames": [
            {"robot": _rounded(f["robot_pos"]), "heading": round(float(f["robot_heading"]), 4), "time": round(
                float(f["time"]), 3), "humans": [_rounded(h) if seen else None
                                                 for h, seen in zip(f["human_pos"], f["visible"], strict=True)]}
            for f in frames]})
    stacked = np.stack(points)
    lo, hi = stacked.min(axis=0) - 1.0, stacked.max(axis=0) + 1.0
    half, centre = float(max(hi - lo)) / 2, (lo + hi) / 2
    return {"time_step": dt, "fov_deg": float(env_cfg.fov_deg), "robot_radius": float(env_cfg.robot_radius),
            "view": [round(float(centre[0]) - half, 3), round(float(centre[0]) + half, 3),
                     round(float(centre[1]) - half, 3), round(float(centre[1]) + half, 3)],
            "sides": sides}


def _rounded(values) -> list[float]:
    return [round(float(v), 3) for v in np.asarray(values, np.float64).ravel()]


def prepare_query(query: Message, env_cfg) -> tuple[bytes, tuple[str, str]]:
    """(the scene as JSON bytes, the two sides' summaries) of a decoded, validated ``preference_query``."""
    summaries = []
    for side, name in ((0, "left"), (1, "right")):
        arrays = {k: v[side] for k, v in query.arrays.items()}
        summaries.append(summary_text(name, summary(arrays)).strip())
    scene = json.dumps(query_scene(query, env_cfg), separators=(",", ":"), allow_nan=False).encode()
    return scene, (summaries[0], summaries[1])


class WebLabeller:
    """The labelling state of every person, over one :class:`PreferenceClient` (see the module docstring)."""

    def __init__(self, client: PreferenceClient, accounts: Mapping[str, str], env_cfg=None, share: float = 0.2,
                 idle_after_s: float = 60.0, margin_s: float = 2.0) -> None:
        from crowd_env.config import EnvConfig

        self.client, self.node = client, client.node
        self.env_cfg = env_cfg or EnvConfig()
        self.tokens = dict(accounts)
        self.share, self.idle_after_s, self.margin_s = share, idle_after_s, margin_s
        self.people = {name: Person(name) for name in accounts}
        self.sessions: dict[str, str] = {}  # session id -> person
        self.shared: dict[str, tuple[Prepared, set[str]]] = {}  # query id -> (its scene, who labelled it)
        self.run_status: dict[str, float] = {}
        self.waiting = "asking the reward model for a query ..."
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._fetch_again_at = 0.0  # monotonic s: a no_query's retry_after
        self.node.subscribe(self.node.keys.status("reward", "*"), self._on_reward_status)
        self._worker = threading.Thread(target=self._prepare_loop, name="web-prepare", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ people
    def login(self, token: str) -> str | None:
        """A new session id for the person whose token this is, or None."""
        for name, expected in self.tokens.items():
            if hmac.compare_digest(token.encode(), expected.encode()):
                sid = secrets.token_urlsafe(24)
                with self._lock:
                    self.sessions[sid] = name
                    self.people[name].last_seen = time.monotonic()
                    self.people[name].active(time.monotonic())
                log.info("web labeller: %s logged in", name)
                self._wake.set()
                return sid
        return None

    def person(self, sid: str | None, active: bool = False) -> Person | None:
        """The person of session ``sid`` (None if none); ``active``: the request came from their input."""
        with self._lock:
            name = self.sessions.get(sid or "")
            if name is None:
                return None
            person = self.people[name]
            person.last_seen = time.monotonic()
            if active:
                person.active(person.last_seen)
                self._wake.set()
            return person

    def _fresh(self, p: Prepared | None, now: float) -> bool:
        return p is not None and (bool(p.shared_from) or now < p.deadline - self.margin_s)

    def queue(self, person: Person) -> dict:
        """The person's current and next query (stale ones dropped: the reward model re-offers them), with the
        run's figures."""
        now = time.monotonic()
        with self._lock:
            if not self._fresh(person.current, now):
                person.current = None
            if not self._fresh(person.next, now):
                person.next = None
            if person.current is None and person.next is not None:
                person.current, person.next = person.next, None
            self._wake.set()
            return {"you": person.name, "current": person.current.view(now) if person.current else None,
                    "next": person.next.view(now) if person.next else None,
                    "waiting": None if person.current else (
                        self.waiting if person.at_work(now, self.idle_after_s) else
                        "paused while you were away: press any key to get queries again"),
                    "accepted": person.accepted,
                    "refused": person.refused, "run": self.figures()}

    def label(self, person: Person, query_id: str, label: str) -> tuple[int, dict]:
        """Send ``person``'s label of ``query_id``; (HTTP status, body)."""
        if label not in LABELS:
            return 400, {"error": f"label: must be one of {', '.join(LABELS)}, got {label!r}"}
        with self._lock:
            held = person.held.get(query_id)
        if held is None:
            return 404, {"error": f"query_id: {query_id!r} is not a query shown to {person.name}"}
        ack = self._send(query_id, label, person.name)
        with self._lock:
            if person.current is not None and person.current.query_id == query_id:
                person.current = None
            if person.next is not None and person.next.query_id == query_id:
                person.next = None
            person.held.pop(query_id, None)
            person.active(time.monotonic())
            if ack is None:
                result = {"accepted": False, "reason": "no_answer",
                          "detail": "the reward model did not answer (restarting?); the query comes back later"}
            else:
                result = {k: ack.meta[k] for k in ("accepted", "reason", "detail", "labels")}
            if result["accepted"]:
                person.accepted += 1
                self._maybe_share(held, person.name, result["reason"])
            else:
                person.refused += 1
        body = self.queue(person)
        body["ack"] = result
        return 200, body

    def _send(self, query_id: str, label: str, labeller: str) -> Message | None:
        for _ in range(3):  # a resend of a stored label comes back as duplicate: safe
            ack = self.client.send(query_id, label, labeller)
            if ack is not None:
                return ack
        return None

    def _maybe_share(self, shown: Prepared, name: str, reason: str) -> None:
        """Keep a share of the first-labelled queries (by id hash) for one more person: a second opinion."""
        if reason == "second_opinion":
            entry = self.shared.get(shown.query_id)
            if entry is not None:
                entry[1].add(name)
                if len(entry[1]) >= 2:
                    del self.shared[shown.query_id]
            return
        if self.share > 0 and len(self.people) > 1 and (
                zlib.crc32(shown.query_id.encode()) % 1000) < self.share * 1000:
            self.shared[shown.query_id] = (shown, {name})
            while len(self.shared) > 200:  # oldest first
                del self.shared[next(iter(self.shared))]

    # ------------------------------------------------------------- preparing
    def _needs_work(self, now: float) -> list[Person]:
        with self._lock:
            return [p for p in self.people.values() if p.at_work(now, self.idle_after_s)
                    and p.name in self.sessions.values()
                    and (not self._fresh(p.current, now) or not self._fresh(p.next, now))]

    def _prepare_loop(self) -> None:
        while not self.node.stop.is_set():
            try:
                started = self._prepare_pass()
            except Exception:  # this thread feeds everyone: a surprise is logged, never the end of the labelling
                log.exception("web labeller: preparing queries failed; trying again")
                started = False
            if not started:
                self._wake.wait(0.5)
                self._wake.clear()

    def _prepare_pass(self) -> bool:
        """Give work to who needs it, empty-handed people first; whether anything was given (False: wait)."""
        now = time.monotonic()
        started = False
        for person in sorted(self._needs_work(now), key=lambda p: (p.current is not None, p.last_seen)):
            shared = self._shared_for(person.name)
            if shared is not None:
                self._give(person, shared)
                started = True
                continue
            if now < self._fetch_again_at:  # the reward model said when to ask again
                break
            message = self._fetch()
            if message is None:
                break
            started = True
            self._prepare(person, message, now + float(message.meta["expires_in"]))
        return started

    def _prepare(self, person: Person, message: Message, deadline: float) -> None:
        try:
            scene, summaries = prepare_query(message, self.env_cfg)
        except Exception as err:  # one it cannot show: the reward model re-offers it after its timeout
            log.error("web labeller: could not prepare query %s: %s", message.meta["query_id"], err)
            return
        self._give(person, Prepared(message.meta["query_id"], int(message.meta["offer"]), deadline,
                                    int(message.meta["labels"]), int(message.meta["budget"]), summaries, scene))

    def _give(self, person: Person, prepared: Prepared) -> None:
        with self._lock:
            now = time.monotonic()
            if not self._fresh(person.current, now):
                person.current = prepared
            elif not self._fresh(person.next, now):
                person.next = prepared
            else:  # both slots filled meanwhile (a shared query): it goes back to the reward model at its timeout
                return
            person.held[prepared.query_id] = prepared
            person.given(now)
            while len(person.held) > 16:
                del person.held[next(iter(person.held))]

    def _shared_for(self, name: str) -> Prepared | None:
        with self._lock:
            for shown, by in list(self.shared.values()):
                if name not in by:
                    by.add(name)  # reserved: no third person gets it meanwhile
                    return Prepared(shown.query_id, shown.offer, math.inf, shown.labels, shown.budget,
                                    shown.summaries, shown.scene, shared_from=",".join(sorted(by - {name})))
            return None

    def _fetch(self) -> Message | None:
        message = self.client.fetch()
        if message is None:
            self.waiting = "the reward model does not answer (not up, or restarting)"
            return None
        if message.type == "no_query":
            self.waiting = f"no query to label now ({message.meta['reason']})"
            self._fetch_again_at = time.monotonic() + min(float(message.meta["retry_after"]), 2.0)
            return None
        self.waiting = "asking the reward model for a query ..."
        return message

    # ----------------------------------------------------------------- figures
    def _on_reward_status(self, sample) -> None:
        message = self.node.status_from(sample)
        if message is not None:
            self.run_status = dict(message.meta.get("stats", {}))

    def figures(self) -> dict:
        """What the page shows of the run: the reward model's version and held-out accuracy, labels and budget,
        and per person their labels, agreement with each other and with the teacher's ground truth."""
        s = self.run_status
        people: dict[str, dict[str, float]] = {}
        for key, value in s.items():
            name, _, who = key.partition("/")
            if who and name in ("labels", "opinions", "agreement", "shared", "teacher_agreement"):
                people.setdefault(who, {})[name] = value
        return {"reward_version": s.get("reward_version"), "holdout_accuracy": s.get("holdout_accuracy"),
                "labels": s.get("labels"), "budget_left": s.get("budget_left"),
                "people_agreement": s.get("people_agreement"), "shared_queries": s.get("shared_queries"),
                "teacher_agreement": s.get("teacher_agreement"), "people": people}


def make_app(labeller: WebLabeller, secure: bool):
    """The Starlette application serving ``labeller``."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
    from starlette.routing import Route

    def who(request: Request) -> Person | None:
        return labeller.person(request.cookies.get(SESSION_COOKIE))

    def unauthorised() -> JSONResponse:
        return JSONResponse({"error": "not logged in: open the login link you were given (or /login?token=...)"},
                            status_code=401)

    def signed_in(sid: str) -> Response:
        response = RedirectResponse("/", status_code=303)
        response.set_cookie(SESSION_COOKIE, sid, httponly=True, samesite="strict", secure=secure, path="/")
        return response

    async def page(request: Request) -> Response:
        person = who(request)
        return HTMLResponse(PAGE if person else LOGIN_PAGE.replace("{error}", ""),
                            headers={"Cache-Control": "no-store"})

    async def login(request: Request) -> Response:
        if request.method == "POST":
            form = await request.form()
            token = str(form.get("token", ""))
        else:
            token = request.query_params.get("token", "")
        sid = labeller.login(token) if token else None
        if sid is None:
            return HTMLResponse(LOGIN_PAGE.replace("{error}", "<p class=err>That token is not one of this "
                                                   "labeller's accounts.</p>"), status_code=401)
        return signed_in(sid)

    def queue(request: Request) -> Response:  # sync: runs in the thread pool (it may take the state lock)
        person = labeller.person(request.cookies.get(SESSION_COOKIE), request.query_params.get("active") == "1")
        return JSONResponse(labeller.queue(person)) if person else unauthorised()

    async def label(request: Request) -> Response:
        person = who(request)
        if person is None:
            return unauthorised()
        try:
            body = await request.json()
        except ValueError:
            return JSONResponse({"error": "body: must be JSON {\"query_id\": ..., \"label\": ...}"}, status_code=400)
        if not isinstance(body, dict) or not isinstance(body.get("query_id"), str) or not isinstance(
                body.get("label"), str):
            return JSONResponse({"error": "body: must be a JSON object with string fields query_id and label"},
                                status_code=400)
        from starlette.concurrency import run_in_threadpool

        status, answer = await run_in_threadpool(labeller.label, person, body["query_id"], body["label"])
        return JSONResponse(answer, status_code=status)

    def scene(request: Request) -> Response:
        person = who(request)
        if person is None:
            return unauthorised()
        qid = request.path_params["query_id"]
        with labeller._lock:
            shown = person.held.get(qid)
        if shown is None:
            return JSONResponse({"error": f"query_id: {qid!r} is not a query shown to {person.name}"},
                                status_code=404)
        return Response(shown.scene, media_type="application/json", headers={"Cache-Control": "private, max-age=600"})

    return Starlette(routes=[Route("/", page), Route("/login", login, methods=["GET", "POST"]),
                             Route("/api/queue", queue), Route("/api/label", label, methods=["POST"]),
                             Route("/scene/{query_id}.json", scene)])


def serve_web_labeller(node: Node, source_id: str, accounts: Mapping[str, str], host: str, port: int,
                       env_cfg=None, tls: tuple[str, str] | None = None, share: float = 0.2,
                       ready: threading.Event | None = None, find_run_s: float = 60.0) -> int:
    """Serve until the run's stop (or Ctrl-C); returns the labels its people got stored."""
    import uvicorn

    client = PreferenceClient(node, source_id)
    client.require_reward_model(find_run_s, say=lambda text: print(text, flush=True))
    labeller = WebLabeller(client, accounts, env_cfg, share=share)
    config = uvicorn.Config(make_app(labeller, secure=tls is not None), host=host, port=port, log_level="warning",
                            ssl_certfile=tls[0] if tls else None, ssl_keyfile=tls[1] if tls else None,
                            lifespan="off")
    server = uvicorn.Server(config)

    def watch() -> None:  # the run's stop ends the web server too
        node.stop.wait()
        server.should_exit = True

    threading.Thread(target=watch, daemon=True).start()
    if ready is not None:
        ready.set()
    try:
        server.run()
    finally:
        node.stop.set()
    return sum(p.accepted for p in labeller.people.values())


LOGIN_PAGE = """<!doctype html><html lang=en><head><meta charset=utf-8><title>navistar labeller: log in</title>
<style>body{font:16px system-ui,sans-serif;margin:3em auto;max-width:30em}.err{color:#b00}</style></head>
<body><h1>navistar labeller</h1>{error}<form method=post action=/login><label>Your token
<input name=token type=password autofocus size=30></label> <button>Log in</button></form></body></html>"""

PAGE = r"""<!doctype html><html lang=en><head><meta charset=utf-8><title>navistar labeller</title>
<style>
body{font:15px system-ui,sans-serif;margin:0 auto;max-width:1000px;padding:0 1em}
header{display:flex;justify-content:space-between;align-items:baseline}
#clip{width:100%;max-width:960px;aspect-ratio:960/490;background:#f4f4f4;display:block}
.sides{display:flex;gap:1em}.sides div{flex:1;background:#fafafa;padding:.4em;font-size:13px}
.buttons{margin:.8em 0;display:flex;gap:.6em}.buttons button{font-size:16px;padding:.5em 1em}
#ack{min-height:1.4em}#ack.no{color:#b00}#ack.ok{color:#070}
table{border-collapse:collapse;font-size:13px}td,th{padding:.15em .6em;border-bottom:1px solid #ddd;text-align:right}
td:first-child,th:first-child{text-align:left}
</style></head><body>
<header><h2>Which robot behaves better?</h2><span id=who></span></header>
<p id=run>connecting to the run ...</p>
<canvas id=clip width=960 height=490 aria-label="both segments, animated"></canvas>
<div class=sides><div id=left></div><div id=right></div></div>
<div class=buttons>
<button id=b-left title="key L or Left arrow">&larr; Left better (L)</button>
<button id=b-equal title="key E">Equal (E)</button>
<button id=b-right title="key R or Right arrow">Right better (R) &rarr;</button>
<button id=b-skip title="key S">Skip (S)</button></div>
<p id=ack></p><p id=timer></p>
<h3>Labellers</h3><table id=people><thead><tr><th>who</th><th>labels</th><th>second opinions</th>
<th>agreement with others</th><th>shared</th><th>agreement with the teacher</th></tr></thead><tbody></tbody></table>
<script>
"use strict";
const $ = id => document.getElementById(id);
const nav = {current: null, next: null, answeredAt: null, timings: [], acks: [], answered: new Set()};
window.navistar = nav;
const fmt = (v, d=2) => v === null || v === undefined ? "-" : (typeof v === "number" ? v.toFixed(d) : v);
const GREEN = "#2ca02c", GOLD = "#ffd700", TRAIL = "#daa520", STAR = "red";
nav.scenes = new Map();  // query id -> promise of its scene (fetched once: the next one while the current shows)
nav.drawn = 0;  // frames drawn so far (the tests read it)
function scene(q) {
  if (!nav.scenes.has(q.query_id))
    nav.scenes.set(q.query_id, fetch(q.scene).then(r => r.ok ? r.json() : Promise.reject(new Error(r.status))));
  return nav.scenes.get(q.query_id);
}
function preload(q) { if (q) scene(q).catch(() => nav.scenes.delete(q.query_id)); }
function star(ctx, x, y, r) {
  ctx.beginPath();
  for (let i = 0; i < 10; i++) { const a = -Math.PI / 2 + i * Math.PI / 5, rr = i % 2 ? r * 0.45 : r;
                                 ctx.lineTo(x + rr * Math.cos(a), y + rr * Math.sin(a)); }
  ctx.closePath(); ctx.fill();
}
// One side at step t, as crowd_env.render draws a frame: trail, goal, FOV wedge, robot, the humans it saw.
function drawSide(ctx, sc, side, name, t, x0) {
  const W = 480, H = 490, top = 22, size = Math.min(W - 8, H - top - 4), ox = x0 + (W - size) / 2, oy = top;
  const [vx0, vx1, vy0, vy1] = sc.view, k = size / (vx1 - vx0);
  const X = x => ox + (x - vx0) * k, Y = y => oy + (vy1 - y) * k;
  const n = side.frames.length, s = Math.min(t, n - 1), f = side.frames[s];
  ctx.fillStyle = "#fff"; ctx.fillRect(ox, oy, size, size);
  ctx.strokeStyle = "#999"; ctx.lineWidth = 1; ctx.strokeRect(ox, oy, size, size);
  ctx.save(); ctx.beginPath(); ctx.rect(ox, oy, size, size); ctx.clip();
  ctx.globalAlpha = 0.7; ctx.strokeStyle = TRAIL; ctx.beginPath();
  for (let i = 0; i <= s; i++) ctx.lineTo(X(side.frames[i].robot[0]), Y(side.frames[i].robot[1]));
  ctx.stroke(); ctx.globalAlpha = 1;
  ctx.fillStyle = STAR; star(ctx, X(side.goal[0]), Y(side.goal[1]), 9);
  const rx = X(f.robot[0]), ry = Y(f.robot[1]);
  if (sc.fov_deg < 360) {
    const half = sc.fov_deg * Math.PI / 360;
    ctx.globalAlpha = 0.15; ctx.fillStyle = GOLD; ctx.beginPath(); ctx.moveTo(rx, ry);
    ctx.arc(rx, ry, 3.0 * k, -f.heading - half, -f.heading + half); ctx.closePath(); ctx.fill(); ctx.globalAlpha = 1;
  }
  ctx.lineWidth = 1; ctx.strokeStyle = "#000";
  f.humans.forEach((h, i) => {
    if (!h) return;
    ctx.globalAlpha = 0.8; ctx.fillStyle = GREEN; ctx.beginPath();
    ctx.arc(X(h[0]), Y(h[1]), side.radius[i] * k, 0, 2 * Math.PI); ctx.fill(); ctx.stroke(); ctx.globalAlpha = 1;
  });
  ctx.fillStyle = GOLD; ctx.beginPath(); ctx.arc(rx, ry, sc.robot_radius * k, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  ctx.fillStyle = "#000"; ctx.font = "10px sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
  f.humans.forEach((h, i) => { if (h) ctx.fillText(String(i + 1), X(h[0]), Y(h[1])); });  // above all, as render
  ctx.restore();
  ctx.fillStyle = "#000"; ctx.font = "13px system-ui,sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "top";
  ctx.fillText(name + "  step " + (s + 1) + "/" + n + "  t = " + f.time.toFixed(2) + " s", x0 + W / 2, 3);
}
function draw(sc, t) {
  const ctx = $("clip").getContext("2d");
  ctx.fillStyle = "#f4f4f4"; ctx.fillRect(0, 0, 960, 490);
  drawSide(ctx, sc, sc.sides[0], "LEFT", t, 0); drawSide(ctx, sc, sc.sides[1], "RIGHT", t, 480);
  nav.drawn++;
}
function play(q, sc) {  // both sides in sync, in real time, holding the last step a second before looping
  clearInterval(nav.player);
  nav.drawnFor = q.query_id;
  document.body.dataset.query = q.query_id;  // on screen: answerable
  const steps = Math.max(sc.sides[0].frames.length, sc.sides[1].frames.length), hold = Math.ceil(1 / sc.time_step);
  let t = 0;
  draw(sc, 0);
  nav.player = setInterval(() => { if (nav.current !== q) return; t = (t + 1) % (steps + hold); draw(sc, t); },
                           1000 * sc.time_step);
}
function show(q) {
  nav.current = q;
  document.body.dataset.query = "";
  for (const id of nav.scenes.keys())  // only the current and next query's scenes are kept
    if (id !== (q || {}).query_id && id !== (nav.next || {}).query_id) nav.scenes.delete(id);
  // Nothing of the previous query stays on screen while this one's scene loads (or if it cannot load).
  clearInterval(nav.player); nav.drawnFor = null; $("clip").style.visibility = "hidden";
  if (!q) { $("left").textContent = ""; $("right").textContent = ""; return; }
  $("left").textContent = q.left; $("right").textContent = q.right;
  nav.shownAt = performance.now();
  const started = nav.answeredAt; nav.answeredAt = null;
  scene(q).then(sc => {
    if (nav.current !== q) return;
    $("clip").style.visibility = "visible";
    play(q, sc);
    if (started !== null) nav.timings.push(performance.now() - started);
  }).catch(e => { nav.scenes.delete(q.query_id); $("ack").className = "no";  // the next poll tries again
                  $("ack").textContent = "could not load this query's scene (" + e.message + ")"; });
}
function render(state) {
  $("who").textContent = "signed in as " + state.you + " (" + state.accepted + " stored)";
  const r = state.run;
  $("run").textContent = "reward model v" + fmt(r.reward_version, 0) + ", held-out accuracy " +
    fmt(r.holdout_accuracy) + ", " + fmt(r.labels, 0) + " labels, " + fmt(r.budget_left, 0) +
    " left in the budget; agreement between people " + fmt(r.people_agreement) + " on " +
    fmt(r.shared_queries, 0) + " shared queries" +
    (state.current ? "" : " | " + (state.waiting || "waiting for queries"));
  const rows = Object.entries(r.people || {}).map(([who, p]) =>
    "<tr><td>" + who.replace(/</g, "&lt;") + "</td><td>" + fmt(p.labels, 0) + "</td><td>" +
    fmt(p.opinions, 0) + "</td><td>" + fmt(p.agreement) + "</td><td>" + fmt(p.shared, 0) + "</td><td>" +
    fmt(p.teacher_agreement) + "</td></tr>");
  document.querySelector("#people tbody").innerHTML = rows.join("");
}
function sync(state) {
  render(state);
  const cur = state.current && !nav.answered.has(state.current.query_id) ? state.current : null;
  if (!cur) { if (nav.current && !state.current) show(null); }
  else if (!nav.current || nav.current.query_id !== cur.query_id) show(cur);
  else if (nav.drawnFor !== cur.query_id && !nav.scenes.has(cur.query_id)) show(cur);  // its scene failed: again
  nav.next = state.next && !nav.answered.has(state.next.query_id) && state.next.query_id !== (cur || {}).query_id
             ? state.next : null;
  preload(nav.next);
}
nav.input = false;  // a key, click or pointer move since the last poll: the person is at the page
for (const kind of ["keydown", "pointerdown", "pointermove", "touchstart"])
  document.addEventListener(kind, () => { nav.input = true; }, {passive: true});
async function refresh() {
  const active = nav.input; nav.input = false;
  try { const res = await fetch("/api/queue" + (active ? "?active=1" : ""));
        if (res.status === 401) { location.reload(); return; }
        sync(await res.json()); } catch (e) { $("run").textContent = "the labeller does not answer: " + e; }
}
async function answer(label) {
  const q = nav.current; if (!q || nav.drawnFor !== q.query_id) return;  // nobody labels what they have not seen
  nav.answered.add(q.query_id);
  nav.answeredAt = performance.now();
  show(nav.next); nav.next = null;  // the next query at once; the label's acknowledgement follows
  const res = await fetch("/api/label", {method: "POST", headers: {"Content-Type": "application/json"},
                                         body: JSON.stringify({query_id: q.query_id, label: label})});
  const body = await res.json();
  const ack = body.ack || {accepted: false, reason: "error", detail: body.error};
  nav.acks.push({query_id: q.query_id, label: label, ...ack});
  $("ack").className = ack.accepted ? "ok" : "no";
  $("ack").textContent = ack.accepted ? ack.detail : "not stored (" + ack.reason + "): " + ack.detail;
  if (body.current !== undefined) sync(body);
}
for (const l of ["left", "right", "equal", "skip"]) $("b-" + l).addEventListener("click", () => answer(l));
document.addEventListener("keydown", e => {
  const k = {l: "left", ArrowLeft: "left", r: "right", ArrowRight: "right", e: "equal", s: "skip"}[e.key];
  if (k) { e.preventDefault(); answer(k); }
});
setInterval(() => { if (nav.current && nav.current.expires_in_s !== null) {
  const left = nav.current.expires_in_s - (performance.now() - nav.shownAt) / 1000;
  $("timer").textContent = left > 0 ? "answer within " + left.toFixed(0) + " s (then it goes to someone else)" :
                                      "this query went back to the queue"; } else $("timer").textContent = ""; }, 500);
// Poll the queue: every 1.5 s while a query shows, every 0.25 s while waiting for one.
(function poll() { refresh().finally(() => setTimeout(poll, nav.current ? 1500 : 250)); })();
</script></body></html>"""
