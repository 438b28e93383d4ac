import pytest

from shared.files import write_text_atomically, write_together

UNENCODABLE = "\ud800"  # a lone surrogate: the write fails after the file was opened


def test_a_file_is_written_whole_into_a_new_directory(tmp_path):
    path = write_text_atomically(tmp_path / "new" / "result.json", "{}\n")
    assert path.read_text() == "{}\n" and [p.name for p in path.parent.iterdir()] == ["result.json"]


def test_a_failed_write_leaves_the_old_file_as_it_was(tmp_path):
    path = write_text_atomically(tmp_path / "config.json", "old\n")
    with pytest.raises(UnicodeEncodeError):
        write_text_atomically(path, "new" + UNENCODABLE)
    assert path.read_text() == "old\n"


def test_files_written_together_are_all_replaced_or_none(tmp_path):
    first, second = tmp_path / "table1.md", tmp_path / "table1.csv"
    write_together({first: "md 1\n", second: "csv 1\n"})
    with pytest.raises(UnicodeEncodeError):
        write_together({first: "md 2\n", second: "csv 2" + UNENCODABLE})
    assert (first.read_text(), second.read_text()) == ("md 1\n", "csv 1\n")
    write_together({first: "md 3\n", second: "csv 3\n"})
    assert (first.read_text(), second.read_text()) == ("md 3\n", "csv 3\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table1.csv", "table1.md"]
