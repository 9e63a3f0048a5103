"""The project's exceptions: one root, so callers can catch everything we raise on purpose."""


class FalconrydError(Exception):
    """Root of every error falconryd raises deliberately (bad config, bad packet, bad command)."""


class ConfigError(FalconrydError):
    """A configuration file or value is wrong; `problems` lists every problem found."""

    def __init__(self, problems: list[str], source: str = "config") -> None:
        self.problems = list(problems)
        self.source = source
        head = f"{source}: {len(self.problems)} problem(s)"
        super().__init__(head + "".join(f"\n  {p}" for p in self.problems))


class BackendError(FalconrydError):
    """A radio backend cannot be chosen, connected or used."""
