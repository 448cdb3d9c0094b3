"""``zslam acl --out DIR``: Zenoh configs for a pipeline under access control, each node with
exactly the rights it needs, identified by user/password.

The router (``router.json5``: the launcher's embedded router or ``zslam router``) denies by
default and allows, per subject:
- every pipeline node (sim, sensor, estimator, recorder, viewer): to declare subscribers,
  queryables and liveliness tokens in the namespace, to receive what is published there, to
  query the flow-control acks and liveliness, and to put its own ``eos/``, ``diag/`` and
  ``ack/`` keys;
- sim: to put ``odom`` and ``truth/pose``, ``truth/landmarks``; sensor: ``scan`` and
  ``truth/associations``; estimator: ``estimate/**`` and replies on ``estimate/state``, and to
  query ``recorder/inputs`` (to resume); recorder: replies on ``recorder/inputs``;
- an outside viewer (``client``): only to subscribe to ``estimate/**`` and get ``estimate/state``.
Each ``<node>.json5`` holds that node's user and password (random, in ``users.txt`` for the
router): ``zslam launch --zenoh-config DIR`` gives each its own. Files holding passwords are
created readable by their owner only.
"""

import json
import pathlib
import secrets

from nodes.support import namespace_argument
from schemas.errors import ZslamError
from schemas.keys import validate_namespace
from zslam.common import write_file
from zslam.node import NODES as NODE_NAMES

OUTSIDE = "client"  # the outside viewer's subject and file
LAUNCHER = "launcher"  # zslam launch --connect: watches the run, puts nothing


def _rule(rule_id: str, messages, flows, keys) -> dict:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow",
            "key_exprs": list(keys)}


def acl_rules(ns: str) -> tuple[list, list, list]:
    """(rules, subjects, policies) of the router's access control for namespace ``ns``."""
    p = ns + "/"
    own = lambda node: [f"{p}eos/{node}", f"{p}diag/{node}", f"{p}ack/{node}"]
    puts = {"sim": [f"{p}odom", f"{p}truth/pose", f"{p}truth/landmarks"],
            "sensor": [f"{p}scan", f"{p}truth/associations"],
            "estimator": [f"{p}estimate/**"], "recorder": [f"{p}recorder/inputs"], "viewer": []}
    rules = [
        _rule("pipeline declares", ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber",
                                    "liveliness_token", "liveliness_query"], ["ingress", "egress"], [p + "**"]),
        _rule("pipeline receives", ["put", "delete", "query", "reply"], ["egress"], [p + "**"]),
        _rule("pipeline queries", ["query"], ["ingress"], [p + "ack/**", p + "alive/**", p + "estimate/state"]),
        _rule("estimator resumes", ["query"], ["ingress"], [p + "recorder/inputs"]),
        _rule("outside viewer subscribes", ["declare_subscriber"], ["ingress", "egress"], [p + "estimate/**"]),
        _rule("outside viewer receives", ["put", "reply"], ["egress"], [p + "estimate/**"]),
        _rule("outside viewer queries", ["query"], ["ingress"], [p + "estimate/state"]),
    ]
    for node in NODE_NAMES:
        rules.append(_rule(f"{node} puts", ["put", "delete", "reply"], ["ingress"], own(node) + puts[node]))
    subjects = [{"id": name, "usernames": [name]} for name in (*NODE_NAMES, LAUNCHER, OUTSIDE)]
    policies = [{"id": f"{node} policy", "subjects": [node],
                 "rules": ["pipeline declares", "pipeline receives", "pipeline queries", f"{node} puts",
                           *(["estimator resumes"] if node == "estimator" else [])]}
                for node in NODE_NAMES]
    policies.append({"id": "launcher policy", "subjects": [LAUNCHER],
                     "rules": ["pipeline declares", "pipeline receives", "pipeline queries"]})
    policies.append({"id": "outside viewer policy", "subjects": [OUTSIDE],
                     "rules": ["outside viewer subscribes", "outside viewer receives", "outside viewer queries"]})
    return rules, subjects, policies


def write_configs(out: pathlib.Path, ns: str) -> dict[str, pathlib.Path]:
    """users.txt, router.json5 and one config per node and for the outside viewer."""
    validate_namespace(ns)
    out.mkdir(parents=True, exist_ok=True)
    passwords = {name: secrets.token_urlsafe(18) for name in ("router", *NODE_NAMES, LAUNCHER, OUTSIDE)}
    users = out / "users.txt"
    write_file(users, "".join(f"{u}:{pw}\n" for u, pw in passwords.items()).encode(), private=True)
    rules, subjects, policies = acl_rules(ns)
    base = {"scouting": {"multicast": {"enabled": False}}}
    router = {**base,
              "transport": {"auth": {"usrpwd": {"user": "router", "password": passwords["router"],
                                                "dictionary_file": str(users.resolve())}}},
              "access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                                 "subjects": subjects, "policies": policies}}
    paths = {"users": users, "router": out / "router.json5"}
    write_file(paths["router"], (json.dumps(router, indent=2) + "\n").encode(), private=True)
    for name in (*NODE_NAMES, LAUNCHER, OUTSIDE):
        paths[name] = out / f"{name}.json5"
        conf = {**base, "transport": {"auth": {"usrpwd": {"user": name, "password": passwords[name]}}}}
        write_file(paths[name], (json.dumps(conf, indent=2) + "\n").encode(), private=True)
    return paths


def check_namespace(config_dir, ns: str) -> None:
    """Refuse a directory whose router ACL grants nothing in namespace ``ns`` (every node would
    wait for rights it never gets)."""
    router = pathlib.Path(config_dir) / "router.json5"
    try:
        text = router.read_text()
    except OSError:
        return
    if "access_control" in text and f'"{ns}/' not in text:
        raise ZslamError(f"the access control in {router} grants nothing in namespace {ns!r}: "
                         f"write configs for it with zslam acl --out DIR --ns {ns}")


def add_arguments(parser) -> None:
    parser.description = ("Writes Zenoh configs for access control into --out: router.json5 (deny by default; each "
                          "node may put only its own keys, an outside viewer may only subscribe to estimate/** and "
                          "get estimate/state), one config per node with its own random password, and client.json5 "
                          "for an outside viewer. Then: zslam launch --zenoh-config DIR.")
    parser.add_argument("--out", required=True, help="directory to write into (created)")
    parser.add_argument("--ns", default="zslam", type=namespace_argument,
                        help="the pipeline's key namespace (default: zslam)")


def run(args) -> int:
    try:
        paths = write_configs(pathlib.Path(args.out), args.ns)
    except ValueError as exc:
        raise ZslamError(str(exc)) from None
    except OSError as exc:
        raise ZslamError(f"cannot write into {args.out}: {exc.strerror}") from None
    for p in paths.values():
        print(p)
    return 0
