"""The run's files as both runtimes write them (hil.results.files): choices.csv row by row and in
batches (the live master's), byte for byte the same."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from hil.results.files import ChoicesCsv
from master.node import Choice

numbers = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, -0.0, 1e-300, 123456789.123, 1e9])
choices = st.lists(st.builds(Choice, numbers, st.integers(-1, 40), numbers, st.just(0.0), st.just(0.0)), max_size=30)


@settings(max_examples=100, deadline=None)
@given(choices)
def test_choices_written_in_a_batch_are_the_rows_written_one_by_one(tmp_path_factory, batch):
    folder = tmp_path_factory.mktemp("c")
    with ChoicesCsv(folder / "rows.csv") as rows:
        for c in batch:
            rows.add(c)
    with ChoicesCsv(folder / "batch.csv") as rows:
        rows.add_many(batch[:len(batch) // 2])
        rows.add_many(batch[len(batch) // 2:])
    assert (folder / "batch.csv").read_bytes() == (folder / "rows.csv").read_bytes()
