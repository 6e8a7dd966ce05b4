"""Hard case: a particle count grown from 10 to 2e5 by repeated ``ParticleState.add`` (1e6 on GPU).

Protection: :meth:`ParticleState.reserve` grows the capacity geometrically (doubling), so the
number of device reallocations is O(log N), not O(number of add calls), and every reallocation
copies the valid particles.
"""

from __future__ import annotations

import math

import numpy as np

from warp_organs.engine.state import FLAG_ACTIVE, ParticleState


def _grow(device, target):
    st = ParticleState(capacity=10, device=device, origin=(600.0, -600.0, 600.0))
    allocs = []
    orig = st._alloc

    def counting_alloc(capacity):
        allocs.append(capacity)
        orig(capacity)

    st._alloc = counting_alloc
    rng = np.random.default_rng(0)
    ref_p, ref_r, ref_l = [], [], []
    st.add(rng.uniform(-50, 50, (10, 3)) + st.origin, 1.0, layer=0)
    ref_p.append(st.positions_numpy().copy())
    ref_r.append(np.ones(10))
    ref_l.append(np.zeros(10, np.int32))
    batch = max(target // 400, 1)  # ~400 add() calls
    calls = 1
    while st.count < target:
        k = min(batch, target - st.count)
        p = rng.uniform(-50, 50, (k, 3)) + st.origin
        r = rng.uniform(0.5, 2.0, k)
        lay = calls % 3
        idx = st.add(p, r, layer=lay)
        assert idx[0] == st.count - k and idx[-1] == st.count - 1
        ref_p.append(p)
        ref_r.append(r)
        ref_l.append(np.full(k, lay, np.int32))
        calls += 1
    return st, allocs, calls, np.concatenate(ref_p), np.concatenate(ref_r), np.concatenate(ref_l)


def test_growth_is_geometric_and_lossless(device):
    target = 200_000 if device == "cpu" else 1_000_000
    st, allocs, calls, p, r, lay = _grow(device, target)
    assert st.count == target
    assert calls > 300  # many small add() calls ...
    # ... but only O(log N) reallocations, each at least doubling
    assert len(allocs) <= math.ceil(math.log2(target / 10)) + 1, allocs
    assert len(allocs) == 10 and calls == 401, (allocs, calls)  # the exact count (issue 21; both targets)
    assert all(b >= 2 * a for a, b in zip(allocs, allocs[1:])), allocs
    assert target <= st.capacity < 2 * target + 10  # no over-allocation blow-up either
    # every particle survived every reallocation (float32 local frame round trip)
    assert np.allclose(st.positions_numpy(), p, atol=1e-4)
    assert np.allclose(st.radii_numpy(), r, rtol=1e-6)
    assert np.array_equal(st.layer_numpy(), lay)
    assert np.all(st.flags_numpy() == FLAG_ACTIVE)
    m = st.masses_numpy()
    assert np.allclose(m, st.density * 4.0 / 3.0 * np.pi * r ** 3, rtol=1e-5)
    assert np.isclose(st.radius_max, r.max()) and np.isclose(st.radius_min, r.min())
