"""The error types nftorch raises on input a user can fix.

Every message names the field or aircraft and what is wrong, so that the CLI can print it as one
line (``nftorch: error: ...``) and exit with status 2.
"""


class NFTorchError(ValueError):
    """Base class of the documented, user-actionable errors."""


class ScenarioError(NFTorchError):
    """A scenario (file, dict or generator arguments) is malformed or physically impossible."""


class ConfigError(NFTorchError):
    """A configuration value (planner, control law, rollout, experiment option) is invalid."""


class NumericalError(NFTorchError):
    """A non-finite value appeared inside a rollout; the message names step, aircraft, quantity."""


class CheckpointError(NFTorchError):
    """A checkpoint file is missing, corrupt or does not match the expected model."""
