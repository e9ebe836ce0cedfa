"""Fingerprints: stable under key order and JSON round trips, changed by any hashed param, blind to runtime."""

import json

from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.fingerprint import canonical_json, file_sha256, fingerprint
from pipeline.params import Runtime
from workflows.graph import sections

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**9, 10**9) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=20)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.text(max_size=8), json_values, max_size=8))
def test_stable_under_key_order_and_json_round_trip(d):
    reordered = dict(reversed(list(d.items())))
    assert fingerprint(d) == fingerprint(reordered)
    assert fingerprint(d) == fingerprint(json.loads(json.dumps(d)))
    assert canonical_json(d) == canonical_json(json.loads(canonical_json(d)))


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(min_size=1, max_size=8), st.integers(), min_size=1, max_size=6), st.data())
def test_any_value_change_changes_fingerprint(d, data):
    key = data.draw(st.sampled_from(sorted(d)))
    changed = dict(d, **{key: d[key] + data.draw(st.integers(1, 1000))})
    assert fingerprint(changed) != fingerprint(d)


def _leaf_paths(d, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaf_paths(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _perturb(v):
    if isinstance(v, bool):
        return not v
    if isinstance(v, int):
        return v + 1
    if isinstance(v, float):
        return v * 1.5 + 0.1
    if isinstance(v, list):
        return [x * 1.5 + 0.1 for x in v]
    return None


def test_every_hashed_param_changes_the_stage_hash():
    """Each field of every stage's params reaches its hashed dict (so a change re-executes the stage)."""
    checked = 0
    for name, model in sections().items():
        base = model()
        for path, value in _leaf_paths(base.hashed()):
            new = _perturb(value)
            if new is None:  # strings/literals: covered by the method tests
                continue
            nested: dict = {}
            cursor = nested
            for p in path[:-1]:
                cursor = cursor.setdefault(p, {})
            cursor[path[-1]] = new
            data = base.model_dump()
            for p, sub in nested.items():
                data[p] = {**data[p], **sub} if isinstance(sub, dict) else sub
            try:
                changed = model(**data)
            except Exception:  # a perturbation outside the valid range; the validator is tested elsewhere
                continue
            assert fingerprint(changed.hashed()) != fingerprint(base.hashed()), (name, path)
            checked += 1
    assert checked >= 20


def test_runtime_knobs_are_not_params():
    hashed_names = {n for m in sections().values() for n in m.model_fields}
    assert not hashed_names & set(Runtime.model_fields)


def test_source_hash_cache_follows_content(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    f = tmp_path / "x.bin"
    f.write_bytes(b"abc")
    h1 = file_sha256(f)
    assert file_sha256(f) == h1
    f.write_bytes(b"abcd")
    assert file_sha256(f) != h1


def test_auto_encoding_hashes_what_it_resolves_to():
    """encoding auto is rays for rgbd-flow and compact elsewhere; the fingerprint sees the resolved value, so an
    oracle run made with the earlier default (compact) stays fresh, and an rgbd-flow one is recomputed."""
    from stages.predict import PredictParams

    auto, compact = PredictParams(), PredictParams(encoding="compact")
    assert auto.resolved_encoding == "compact" and auto.hashed() == compact.hashed()
    flow = PredictParams(predictor="rgbd-flow")
    assert flow.resolved_encoding == "rays"
    assert flow.hashed() == PredictParams(predictor="rgbd-flow", encoding="rays").hashed()
    assert flow.hashed() != PredictParams(predictor="rgbd-flow", encoding="compact").hashed()
    assert PredictParams(predictor="rgbd-flow", encoding="lossless").resolved_encoding == "lossless"
