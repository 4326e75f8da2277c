"""The NDI-FTSMC's model of PX4's allocation, compiled (companion.control.px4_allocation):
the interpreted allocator's results to the bit (moved here from tests/test_observer_fused.py)."""

from companion.vehicle import load_vehicle

P = load_vehicle("f450")


def test_the_compiled_px4_allocation_is_the_interpreted_one_to_the_bit():
    import random

    from companion.control.px4_allocation import CompiledPx4Allocator, Px4Allocator
    from companion.mixer import Mixer

    rng = random.Random(3)
    mixer = Mixer(P)
    for airmode in (0, 1, 2):
        for fac in (0.0, 0.4):
            ref, fast = Px4Allocator(mixer, airmode, fac), CompiledPx4Allocator(mixer, airmode, fac)
            for _ in range(3000):
                thrust = rng.choice((rng.uniform(0.0, 1.0), 0.0, 1.0, rng.uniform(-0.2, 1.3)))
                torque = tuple(rng.choice((rng.gauss(0.0, 0.3), rng.gauss(0.0, 2.0), 0.0)) for _ in range(3))
                assert fast.allocate(thrust, torque) == ref.allocate(thrust, torque), (airmode, fac, thrust, torque)
