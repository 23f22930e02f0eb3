"""The project's exception hierarchy: every error a user can cause is one of these."""


class CompanionError(Exception):
    """Base of every error the companion raises on purpose."""


class ConfigError(CompanionError):
    """A configuration file or value is invalid; the message names the key."""


class LayoutError(ConfigError):
    """The accelerometer layout cannot observe the body rates (or not as the method needs)."""


class InputDataError(CompanionError):
    """An input file (replay .npz, .tlog) is missing, malformed or inconsistent."""


class LinkError(CompanionError):
    """A MAVLink link could not be opened or failed while running."""
