"""The file and datagram parsers under mutated inputs (tests/fuzz_inputs.py): each returns or
raises its documented error, nothing escapes. Seeded; the long campaign is
``python -m tests.fuzz_inputs --cases N``."""

import pytest

from tests import fuzz_inputs

# cases per parser: the ones that load the calibration in a child process (calibration, and the
# session's replay, which loads its config) cost ~0.3-0.6 s a case; the rest a few ms
CASES = {"calibration": 10, "session": 8}


@pytest.mark.parametrize("name", sorted(fuzz_inputs.PARSERS))
def test_nothing_escapes_a_parser(name):
    outcomes = [fuzz_inputs.run_case(name, seed) for seed in range(CASES.get(name, 40))]
    escaped = [o for o in outcomes if o not in ("ok", "refused")]
    assert not escaped, escaped[0]
    assert "refused" in outcomes  # the mutations do reach the parser's checks


def test_an_escape_is_reported(monkeypatch):
    # the harness itself: an error the parser does not document is an escape, with its traceback
    def case(folder, rng):
        raise IndexError("a bug")

    monkeypatch.setitem(fuzz_inputs.PARSERS, "broken", (case, ValueError))
    outcome = fuzz_inputs.run_case("broken", 0)
    assert "IndexError: a bug" in outcome
