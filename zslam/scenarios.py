"""``zslam scenarios``: the scenarios ``zslam launch`` can run by name."""

from zslam.common import list_scenarios


def add_arguments(parser) -> None:
    parser.description = "Scenario files in ./scenarios and the project's scenarios/, with their first comment line."


def run(args) -> int:
    for name, path, about in list_scenarios():
        print(f"{name:<12} {about}  ({path})")
    return 0
