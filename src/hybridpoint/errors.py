"""Typed exceptions. Every user mistake raises a subclass of :class:`HybridPointError`
whose message is one line naming the problem; the CLI prints it and exits with code 2."""


class HybridPointError(Exception):
    """Base class of all errors that are the user's to fix (bad input, bad file, bad config)."""


class PointCloudError(HybridPointError, ValueError):
    """A point cloud is unusable: empty, too few points, NaN/Inf, wrong shape."""


class FileFormatError(HybridPointError, ValueError):
    """A file cannot be read or written: unknown extension, truncated, corrupt, a directory."""


class ConfigError(HybridPointError, ValueError):
    """Unknown preset, invalid option or inconsistent configuration."""


class CheckpointError(HybridPointError, ValueError):
    """A checkpoint is missing, corrupt, or does not match the model (keys, shapes)."""


class RegistrationError(HybridPointError, RuntimeError):
    """Registration could not produce a transform (e.g. no node correspondence)."""


class TrainingError(HybridPointError, RuntimeError):
    """Training cannot go on (diverged: too many consecutive non-finite losses)."""
