"""The shipped CAN message set (DBC files). ``path(name)`` gives the file of a shipped database."""

from pathlib import Path

DIR = Path(__file__).parent


def path(name: str) -> Path:
    return DIR / name
