"""The robot_sim service shell: joins the bus, declares its liveliness token and reports its
ServiceStatus once a second. Its core arrives with its own issue; until then it publishes its
status and nothing else (no invented data)."""

from shared.runtime import service_main

NAME = "robot_sim"


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, None, argv)
