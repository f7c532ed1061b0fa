"""Zenoh JSON5 config files: load them, fill `${NAME}` placeholders, and build a fleet's ACL.

A deployment config (see `deploy/secure/`) is a plain Zenoh 1.x JSON5 file, passed to Zenoh
untouched when it holds no placeholder. Templates may hold `${NAME}` placeholders (upper-case
names by convention, inside JSON strings) for what differs per machine or per test: certificate
paths, ports, the fleet id, a robot's user name and password. Each value is escaped as JSON string
content, so a path with a backslash or a quote stays one string. Any `${...}` left without a value
(a lower-case name too) is an error naming it, its line and how to render the template, never an
empty string and never handed to Zenoh.

`fleet_acl` builds the `access_control` section that gives each robot exactly its own keys
(docs/architecture.md §4) and the server its role; `deploy/secure/router.json5` is its output for two
robots, written out by hand so it can be read, and a test keeps the two equal.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from fleetloc.factors.base import check_id
from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.transports.zenoh_keys import FleetKeys, check_robot_id

#: a `${NAME}` placeholder: any name, so that a lower-case one is not handed to Zenoh as it is
PLACEHOLDER_RE = re.compile(r"\$\{([^}\s]*)\}")


def render_hint(template: str) -> str:
    """How a template becomes a config Zenoh can load (deploy/secure/README.md, "Step by step")."""
    return (f"render it first: python -m fleetloc.tools.secure_router --config {template} --set NAME=VALUE ... "
            f"--render OUT.json5 (deploy/secure/README.md, 'Step by step')")


class ZenohConfigError(FleetlocError):
    """A Zenoh config file could not be read, filled or parsed; the message names the file."""


def placeholders(text: str) -> set[str]:
    """Names of the `${NAME}` placeholders in a config text."""
    return set(PLACEHOLDER_RE.findall(text))


def fill_placeholders(text: str, values: Mapping[str, object], source: str = "<text>") -> str:
    """Replace every `${NAME}` in `text` by `values[NAME]` escaped as JSON string content.

    Raises ZenohConfigError when any has no value, naming `source`, the line of the first one, the
    others and how to render the template. Values that no placeholder uses are ignored, so one
    mapping can fill several templates.
    """
    missing = [m for m in PLACEHOLDER_RE.finditer(text) if m.group(1) not in values]
    if missing:
        names = list(dict.fromkeys(m.group(0) for m in missing))
        line = text.count("\n", 0, missing[0].start()) + 1
        more = f" (and {', '.join(names[1:])})" if len(names) > 1 else ""
        raise ZenohConfigError(f"{source}:{line}: placeholder {names[0]}{more} has no value: the file is a "
                               f"template; {render_hint(source)}")
    return PLACEHOLDER_RE.sub(lambda m: json.dumps(str(values[m.group(1)]))[1:-1], text)


def render_config(path: str | Path, values: Mapping[str, object], out_path: str | Path) -> Path:
    """Fill the template at `path` and write the concrete config (for `--zenoh-config`) to `out_path`.

    The file is written with mode 0600 (a client config holds its password). Zenoh's `from_file`
    picks the parser by the suffix (`.json5`, `.json`, `.yaml`), so `out_path` must end in `.json5`
    or `.json`.
    """
    out = Path(out_path)
    if out.suffix not in (".json5", ".json"):
        raise ZenohConfigError(f"{out}: name the rendered config *.json5 (zenoh.Config.from_file goes by the suffix)")
    text = fill_placeholders(_read(path), values, str(path))
    _parse(text, str(path))  # refuse to write a file Zenoh would not load
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    out.chmod(0o600)  # also when the file existed before with a wider mode
    return out


def load_config(path: str | Path, values: Mapping[str, object] | None = None) -> zenoh.Config:
    """A zenoh.Config from a JSON5 file; `${NAME}` placeholders are filled from `values`.

    A file without placeholders goes to `zenoh.Config.from_file` untouched. With `values` None, a
    file that holds placeholders is an unrendered template: ZenohConfigError naming the first one
    and the render step (fill_placeholders).
    """
    text = _read(path)
    if not placeholders(text):
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError
            raise ZenohConfigError(f"{path}: zenoh refused the config: {exc}") from exc
    return _parse(fill_placeholders(text, values or {}, str(path)), str(path))


def config_from_dict(data: Mapping[str, Any]) -> zenoh.Config:
    """A zenoh.Config from a plain dict (JSON is valid JSON5)."""
    return _parse(json.dumps(data), "<dict>")


def fleet_acl(fleet: str, robots: Sequence[str], server_user: str = "server",
              bind_certs: bool = False) -> dict[str, Any]:
    """The `access_control` section for one fleet: each robot its own keys, the server its role.

    Keys are those of transports.zenoh_keys.FleetKeys. Robot r (Zenoh user name r) may, at the
    router: put `fleetloc/<fleet>/r/obs/*`; declare the liveliness token `fleetloc/<fleet>/r/alive`;
    subscribe to (and receive) its own `estimate`, `rejected` and `ack`; query (and get replies on)
    its snapshot `fleetloc/<fleet>/estimate/r`; watch the server's token
    `fleetloc/<fleet>/server/alive`; serve requests on its own `fleetloc/<fleet>/r/rpc/*` and ask
    any robot's `fleetloc/<fleet>/*/rpc/*` (robot-to-robot requests, transports.rpc). The server
    user may subscribe to (and receive) every robot's observations, put every estimate, rejection and ack, serve `fleetloc/<fleet>/estimate/**`,
    declare its own token and watch the robots', and (replicated servers, `fleetloc serve --standby`)
    declare, watch, put, subscribe, serve and query anything under `fleetloc/<fleet>/server/**` (the
    primary and standby tokens, the log stream, its history). Everything else is denied
    (`default_permission: "deny"`): no robot sees another robot's data, nobody may put `truth`
    (simulators only, not in this deployment), and `fleetloc/<fleet>/estimate/all` is the server's
    alone. Flows are seen from the router: `ingress` is what a client sends, `egress` what the
    router hands it.

    The `see-*` rules let the router tell a client that a matching subscriber or queryable exists
    (no data). They are needed, measured with zenoh 1.10: once a client declares a publisher (or a
    querier) it learns the matching subscribers (queryables) through the router, and puts (queries)
    without a known match are dropped inside the client; a denied declaration makes every put after
    the first vanish. A declaration passes an egress rule only if the rule's key expression
    includes the declared one, so the robots see the server's `fleetloc/<fleet>/*/obs/*`
    subscription whole.

    `bind_certs=True` (for mTLS) adds `cert_common_names: [user]` to each subject: Zenoh then
    matches a subject only when the TLS client certificate's CN and the user name both match, so a
    stolen password without the robot's key (or a robot's key with another robot's password) gets
    nothing through.
    """
    k = FleetKeys(fleet)  # checks the fleet id
    check_id("server_user", server_user)
    if not robots:
        raise ValidationError("robots", robots, "at least one robot id is needed")
    for robot in robots:
        check_robot_id("robot", robot)
    if len(set(robots)) != len(robots) or server_user in robots:
        raise ValidationError("robots", list(robots), "robot ids must be unique and differ from the server user")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def role(subject: str, user: str, grants: list[tuple[str, str, list[str], list[str]]]) -> None:
        ids = []
        for name, flow, messages, key_exprs in grants:
            ids.append(f"{subject}-{name}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow],
                          "messages": messages, "key_exprs": key_exprs})
        subjects.append({"id": subject, "usernames": [user]})
        if bind_certs:
            subjects[-1]["cert_common_names"] = [user]
        policies.append({"rules": ids, "subjects": [subject]})

    for r in robots:
        own = [k.estimate(r), k.rejected(r), k.ack(r)]
        role(f"robot-{r}", r, [
            ("put-obs", "ingress", ["put"], [k.obs(r, "*")]),
            ("see-server-sub", "egress", ["declare_subscriber"], [k.all_obs]),
            ("alive", "ingress", ["liveliness_token"], [k.alive(r)]),
            ("sub-own", "ingress", ["declare_subscriber"], own),
            ("recv-own", "egress", ["put"], own),
            ("query-own", "ingress", ["query"], [k.snapshot_of(r)]),
            ("reply-own", "egress", ["reply"], [k.snapshot_of(r)]),
            ("see-server-queryable", "egress", ["declare_queryable"], [k.snapshot]),
            ("watch-server", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [k.server_alive]),
            ("see-server", "egress", ["liveliness_token"], [k.server_alive]),
            # robot-to-robot requests (transports.rpc, e.g. the DMLS handshake): serve its own
            # services, ask any robot's
            ("serve-own-rpc", "ingress", ["declare_queryable", "reply"], [k.rpc(r, "*")]),
            ("recv-own-rpc", "egress", ["query"], [k.rpc(r, "*")]),
            ("ask-rpc", "ingress", ["query"], [k.rpc("*", "*")]),
            ("see-rpc", "egress", ["declare_queryable", "reply"], [k.rpc("*", "*")]),
        ])
    out = [k.estimate("*"), k.rejected("*"), k.ack("*")]
    replicas = f"{k.prefix}/server/**"
    role("server", server_user, [
        ("sub-obs", "ingress", ["declare_subscriber"], [k.all_obs]),
        ("recv-obs", "egress", ["put"], [k.all_obs]),
        ("put-out", "ingress", ["put"], out),
        ("see-robot-subs", "egress", ["declare_subscriber"], out),
        ("serve", "ingress", ["declare_queryable", "reply"], [k.snapshot]),
        ("queries", "egress", ["query"], [k.snapshot]),
        ("alive", "ingress", ["liveliness_token"], [k.server_alive]),
        ("watch-alive", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [k.all_alive]),
        ("see-alive", "egress", ["liveliness_token"], [k.all_alive]),
        # replicated servers (--standby, transports.replication): the primary and its standbys share
        # the server user; their tokens, the log stream and its history are under F/server/**
        ("replicas", "ingress", ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query", "put",
                                 "declare_subscriber", "declare_queryable", "reply", "query"], [replicas]),
        ("see-replicas", "egress", ["liveliness_token", "put", "declare_subscriber", "declare_queryable", "reply",
                                    "query"], [replicas]),
    ])
    return {"enabled": True, "default_permission": "deny",
            "rules": rules, "subjects": subjects, "policies": policies}


def _read(path: str | Path) -> str:
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise ZenohConfigError(f"{path}: cannot read the Zenoh config: {exc}") from exc


def _parse(text: str, source: str) -> zenoh.Config:
    try:
        return zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh raises its own ZError
        raise ZenohConfigError(f"{source}: zenoh refused the config: {exc}") from exc
