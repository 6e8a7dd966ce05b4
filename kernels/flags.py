"""The particle flag bits: the one definition, for the host (plain ints, used by
:mod:`warp_organs.engine.state`) and for the kernels (``wp.constant`` of ``uint32``). No kernels here,
so importing it compiles nothing."""

import warp as wp

ACTIVE = 1
"""Bit 0: the slot holds a live particle."""
PINNED = 2
"""Bit 1: the particle does not move (velocity kept at zero)."""
IN_CONTACT = 4
"""Bit 2: the particle touched the wall (centre closer than R + margin) last step."""

FLAG_ACTIVE = wp.constant(wp.uint32(ACTIVE))
FLAG_PINNED = wp.constant(wp.uint32(PINNED))
FLAG_IN_CONTACT = wp.constant(wp.uint32(IN_CONTACT))
