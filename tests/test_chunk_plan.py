import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline.config import resolve
from pipeline.errors import ConfigError, InputError
from stages.chunk import plan_chunks
from workflows.graph import sections


@given(st.integers(2, 600), st.integers(2, 40), st.data())
def test_plan_covers_video_with_full_chunks_and_bounded_overlaps(n, L, data):
    O = data.draw(st.integers(1, L - 1))
    ranges = plan_chunks(n, L, O)
    assert ranges[0][0] == 0 and ranges[-1][1] == n - 1
    for s, e in ranges[:-1]:
        assert e - s + 1 == L                  # every chunk but the last has full length
    s, e = ranges[-1]
    assert O + 1 <= e - s + 1 <= L or (len(ranges) == 1 and e - s + 1 == n)
    for (s0, e0), (s1, e1) in zip(ranges, ranges[1:]):
        assert s1 > s0 and e1 > e0
        assert O <= e0 - s1 + 1 <= 2 * O       # overlap O..2O, the last one included
    for (s0, e0), (s1, _) in zip(ranges[:-2], ranges[1:-1]):
        assert s1 == e0 - O + 1                # s_{k+1} = e_k - O + 1 (all but the last chunk)


def test_paper_example():
    assert plan_chunks(40, 16, 4) == [(0, 15), (12, 27), (24, 39)]
    assert plan_chunks(41, 16, 4) == [(0, 15), (12, 27), (24, 39), (36, 40)]   # short tail: overlap O
    assert plan_chunks(48, 16, 4) == [(0, 15), (12, 27), (24, 39), (32, 47)]   # anchored: overlap 2 O
    assert plan_chunks(20, 16, 4) == [(0, 15), (12, 19)]                       # was (4, 19): overlap 12


def test_bad_lengths():
    with pytest.raises(InputError, match="at least 2"):
        plan_chunks(1, 16, 4)
    with pytest.raises(ConfigError, match="overlap"):
        resolve(sections(), overrides=["chunk.length=4", "chunk.overlap=4"])
    with pytest.raises(ConfigError, match="unknown param chunk.lenght"):
        resolve(sections(), overrides=["chunk.lenght=4"])
    with pytest.raises(ConfigError, match="chunk.length"):
        resolve(sections(), overrides=["chunk.length=abc"])
