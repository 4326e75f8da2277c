"""Old home of PX4's low pass and control allocator, now in :mod:`companion.control.px4_loops`.

Kept only for companion/control/ndi_ftsmc.py and ndi_ftsmc_compiled.py, which import these
names and are being rewritten at the same time (issue 21); delete this module once they import
from px4_loops. No math here.
"""

from __future__ import annotations

from .px4_loops import LowPass2p, Px4Allocator
from .px4_loops import allocate as _allocate_k

#: the allocator is compiled (px4_loops); the old "compiled" subclass is the class itself
CompiledPx4Allocator = Px4Allocator


def compiled_allocation_available() -> bool:
    return True


__all__ = ["LowPass2p", "Px4Allocator", "CompiledPx4Allocator", "compiled_allocation_available", "_allocate_k"]
