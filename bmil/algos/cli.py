"""CLI commands of the trainer (filled in by the trainer module)."""


def add_commands(sub) -> None:
    return None
