"""The fleet QA's groups: devices of another unit are never one population with the others."""

import numpy as np

from spherecal.fleet.qa import fleet_qa


def _row(i, field, offset, units=""):
    r = {"device": f"d{i:03d}", "session": "", "status": "ok", "sensor": "magnetometer", "units": units,
         "calibrated_units": units, "field": field}
    for k, a in enumerate("xyz"):
        r[f"offset_{a}"] = offset[k]
    for p in range(3):
        for q in range(3):
            r[f"matrix_{p}{q}"] = 1.0 if p == q else 0.0
    return r


def test_devices_of_unknown_unit_are_grouped_by_the_scale_of_their_field():
    """Ten devices in counts (field about 1000) and ten in gauss (0.5), none with a stated unit: two
    groups, and nobody flagged for being in the other unit (pooled, every gauss device's offset of 0.1
    is 'an outlier' beside counts of 200)."""
    rng = np.random.default_rng(0)
    rows = [_row(i, 1000 * (1 + 0.02 * rng.normal()), 200 + rng.normal(size=3) * 5) for i in range(10)]
    rows += [_row(10 + i, 0.5 * (1 + 0.02 * rng.normal()), 0.1 + rng.normal(size=3) * 0.003) for i in range(10)]
    qa = fleet_qa(rows)
    assert len(qa["groups"]) == 2 and all(g["devices"] == 10 for g in qa["groups"])
    assert not [f for f in qa["flags"] if f["parameter"].startswith("offset")]
    # with their units stated, the same: one group per unit
    for r in rows:
        r["units"] = r["calibrated_units"] = "counts" if r["field"] > 10 else "gauss"
    assert len(fleet_qa(rows)["groups"]) == 2
