"""Config helpers, the shipped templates, the ACL generator and the secrets generator (no network)."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from fleetloc.factors.errors import ValidationError
from fleetloc.tools.make_certs import make_certs, read_users
from fleetloc.tools.secure_router import main as router_main
from fleetloc.transports.zenoh_config import (ZenohConfigError, config_from_dict, fill_placeholders, fleet_acl,
                                              load_config, placeholders, render_config)

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "secure"
VALUES = {"SECRETS_DIR": "/srv/secrets", "ROUTER_HOST": "127.0.0.1", "PORT": 7447, "FLEET": "f",
          "SERVER_PASSWORD": "pw-s", "ROBOT": "A", "ROBOT_PASSWORD": "pw-a"}


def _get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def test_security_shipped_router_acl_is_the_generated_one():
    router = load_config(DEPLOY / "router.json5", VALUES)
    generated = config_from_dict({"access_control": fleet_acl("f", ["A", "B"], "server")})
    assert _get(router, "access_control") == _get(generated, "access_control")
    assert _get(router, "mode") == "router"
    assert _get(router, "listen/endpoints") == ["tls/127.0.0.1:7447"]
    assert _get(router, "transport/link/protocols") == ["tls"]
    assert _get(router, "transport/auth/usrpwd/dictionary_file") == "/srv/secrets/users.txt"


@pytest.mark.parametrize("name,user,password", [("server.json5", "server", "pw-s"), ("robot.json5", "A", "pw-a")])
def test_security_client_templates_fill(name, user, password):
    cfg = load_config(DEPLOY / name, VALUES)
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == ["tls/127.0.0.1:7447"]
    assert _get(cfg, "transport/link/tls/root_ca_certificate") == "/srv/secrets/ca.pem"
    assert _get(cfg, "transport/auth/usrpwd") == {"user": user, "password": password, "dictionary_file": None}


def test_security_placeholders_are_escaped_and_required(tmp_path):
    text = '{ transport: { link: { tls: { root_ca_certificate: "${DIR}/ca.pem" } } } }'
    assert placeholders(text) == {"DIR"}
    odd = 'C:\\certs "x"'
    cfg = zenoh.Config.from_json5(fill_placeholders(text, {"DIR": odd}))
    assert _get(cfg, "transport/link/tls/root_ca_certificate") == odd + "/ca.pem"
    with pytest.raises(ZenohConfigError, match="DIR"):
        fill_placeholders(text, {"OTHER": "x"})
    with pytest.raises(ZenohConfigError, match="ROBOT_PASSWORD"):
        load_config(DEPLOY / "robot.json5", {k: v for k, v in VALUES.items() if k != "ROBOT_PASSWORD"})
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="bad.json5"):
        load_config(bad)


def test_security_render_writes_a_file_zenoh_loads_untouched(tmp_path):
    out = render_config(DEPLOY / "robot.json5", VALUES, tmp_path / "robot-A.json5")
    assert placeholders(out.read_text()) == set()
    assert stat.S_IMODE(out.stat().st_mode) == 0o600  # it holds the robot's password
    cfg = zenoh.Config.from_file(str(out))
    assert _get(cfg, "transport/auth/usrpwd/user") == "A"
    with pytest.raises(ZenohConfigError):  # nothing written when a value is missing
        render_config(DEPLOY / "robot.json5", {}, tmp_path / "none.json5")
    assert not (tmp_path / "none.json5").exists()
    with pytest.raises(ZenohConfigError, match="json5"):
        render_config(DEPLOY / "robot.json5", VALUES, tmp_path / "robot.conf")


def test_security_fleet_acl_refuses_bad_ids():
    for fleet, robots in [("f", []), ("f", ["a/b"]), ("f", ["**"]), ("f/x", ["A"]), ("f", ["A", "A"]),
                          ("f", ["server"])]:
        with pytest.raises(ValidationError):
            fleet_acl(fleet, robots)


def test_security_router_cli_print_acl_and_refusals(tmp_path, capsys):
    assert router_main(["--print-acl", "--fleet", "f", "--robots", "A,B"]) == 0
    assert json.loads(capsys.readouterr().out) == {"access_control": fleet_acl("f", ["A", "B"])}
    out = tmp_path / "robot.json5"
    sets = [f"--set={k}={v}" for k, v in VALUES.items()]
    assert router_main(["--config", str(DEPLOY / "robot.json5"), *sets, "--render", str(out)]) == 0
    assert router_main(["--config", str(out)]) == 2  # a client config is not a router config
    assert "mode" in capsys.readouterr().err
    assert router_main(["--config", str(DEPLOY / "router.json5")]) == 2  # placeholders without values
    assert router_main(["--config", str(DEPLOY / "router.json5"), "--set", "PORT"]) == 2


def test_security_router_fails_closed_on_a_broken_acl(tmp_path, capsys):
    """A policy naming a rule that does not exist: Zenoh refuses to open, the router does not run."""
    made = make_certs(tmp_path / "s", users=["server", "A", "B"], days=1)
    text = (DEPLOY / "router.json5").read_text().replace('rules: ["robot-A-put-obs",',
                                                         'rules: ["robot-A-missing", "robot-A-put-obs",')
    bad = tmp_path / "router.json5"
    bad.write_text(text)
    sets = [f"--set={k}={v}" for k, v in {**VALUES, "SECRETS_DIR": made.out_dir, "PORT": 0}.items()]
    assert router_main(["--config", str(bad), *sets]) == 1
    assert "robot-A-missing" in capsys.readouterr().err


def test_security_make_certs(tmp_path):
    made = make_certs(tmp_path / "s", clients=["A"], users=["server", "A"], days=1)
    for key in (made.ca_key, made.router_key, made.client_certs["A"][1], made.users_file):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    assert stat.S_IMODE(made.out_dir.stat().st_mode) == 0o700
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(made.ca_cert), str(made.router_cert),
                             str(made.client_certs["A"][0])], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    for host in ("localhost", "127.0.0.1"):
        check = subprocess.run(["openssl", "x509", "-in", str(made.router_cert), "-noout",
                                "-checkip" if host[0].isdigit() else "-checkhost", host],
                               capture_output=True, text=True)
        assert "does match" in check.stdout, check.stdout
    other = make_certs(tmp_path / "o", days=1)
    wrong = subprocess.run(["openssl", "verify", "-CAfile", str(other.ca_cert), str(made.router_cert)],
                           capture_output=True, text=True)
    assert wrong.returncode != 0
    users = read_users(made.users_file)
    assert users == made.passwords and set(users) == {"server", "A"}
    assert len(set(users.values())) == 2 and all(len(p) >= 32 for p in users.values())
    with pytest.raises(ValidationError):
        make_certs(tmp_path / "x", users=["bad:name"])
    cli = subprocess.run([sys.executable, "-m", "fleetloc.tools.make_certs", "--out", str(tmp_path / "c"),
                          "--days", "0"], capture_output=True, text=True)
    assert cli.returncode == 2 and "days" in cli.stderr
