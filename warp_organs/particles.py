"""Compatibility shim: the particle state and the flag bits live in
:mod:`warp_organs.engine.state`. Import from there."""

from __future__ import annotations

from ._util import default_device  # noqa: F401
from .engine.state import _FIELDS, FLAG_ACTIVE, FLAG_IN_CONTACT, FLAG_PINNED, ParticleState  # noqa: F401
from .errors import WarpOrgansError  # noqa: F401

__all__ = ["ParticleState", "FLAG_ACTIVE", "FLAG_PINNED", "FLAG_IN_CONTACT"]
