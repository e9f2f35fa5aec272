"""What the package raises."""


class SkyfleetError(RuntimeError):
    """A skyfleet run could not go on."""


class ConfigError(SkyfleetError, ValueError):
    """A bad preset, config field, or argument; names it and the allowed range."""


class DaemonError(SkyfleetError):
    """env-daemon died, hung, or speaks another protocol version."""


class ActionError(SkyfleetError, ValueError):
    """An action the world cannot take: outside the mask, or for a vehicle that is not deciding."""
