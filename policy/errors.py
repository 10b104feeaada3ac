"""Errors of the policy package; each says what is wrong in words a user can act on."""

from sgdapp.drivers.interfaces import SgdappError


class PolicyError(SgdappError):
    """Base class: the policy cannot produce an action or train."""


class PolicyInputError(PolicyError, ValueError):
    """An observation or dataset array is malformed (shape, NaN, labels out of range)."""


class EmptyCloudError(PolicyInputError):
    """No usable point is left (camera blocked, depth missing, or everything cropped)."""


class CheckpointError(PolicyError):
    """A checkpoint folder is missing, partial, or from an incompatible version."""
