"""The studies' one markdown-table builder (trainer/studies/markdown.py)."""
import pytest

from trainer.studies.markdown import table


@pytest.mark.unit
def test_a_table_row_must_have_its_headers_cells():
    assert table(["a", "b"], [[1, ""], ["x", 2.5]]) == ["| a | b |", "|---|---|", "| 1 |  |", "| x | 2.5 |"]
    with pytest.raises(ValueError, match="3 cells under 2 headings"):
        table(["a", "b"], [[1, 2, 3]])
