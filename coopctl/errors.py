"""Input errors, raised at the boundary (file loading, API entry), never inside jit."""

from __future__ import annotations


class ConfigError(ValueError):
    """Bad input: a list of (file, field, what was expected) problems."""

    def __init__(self, problems):
        self.problems = list(problems)
        super().__init__("\n".join(f"{f}: {k}: {m}" for f, k, m in self.problems))


class Problems:
    """Collects every problem of one file, so the user sees them all at once."""

    def __init__(self, file: str):
        self.file = file
        self.items: list[tuple[str, str, str]] = []

    def add(self, field: str, message: str) -> None:
        self.items.append((self.file, field, message))

    def __bool__(self) -> bool:
        return bool(self.items)

    def error(self) -> ConfigError:
        return ConfigError(self.items)
