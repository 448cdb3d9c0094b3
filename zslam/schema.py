"""``zslam schema [NAME]``: the JSON Schema of a message type (or the list of them)."""

import json

from schemas import MESSAGE_TYPES, json_schema
from schemas.errors import ZslamError


def add_arguments(parser) -> None:
    parser.add_argument("name", nargs="?", help="message type (default: list them)")


def run(args) -> int:
    if not args.name:
        print("\n".join(MESSAGE_TYPES))
        return 0
    try:
        print(json.dumps(json_schema(args.name), indent=2))
    except KeyError as exc:
        raise ZslamError(exc.args[0]) from None
    return 0
