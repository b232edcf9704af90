"""staged_output_dir / staged_output_file: all or nothing, never overwrite unasked."""

from __future__ import annotations

import pytest

from selfcal_cli.errors import OutputExistsError
from selfcal_cli.io.output import staged_output_dir, staged_output_file


class Boom(Exception):
    pass


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


class TestStagedOutputDir:
    def test_success_renames_into_place(self, tmp_path):
        final = tmp_path / "out"
        with staged_output_dir(final, overwrite=False) as staged:
            assert staged.parent == tmp_path and staged != final and not final.exists()
            (staged / "a.txt").write_text("a")
        assert (final / "a.txt").read_text() == "a"
        assert _listing(tmp_path) == ["out"]  # no temporary left behind

    def test_creates_missing_parents(self, tmp_path):
        final = tmp_path / "x" / "y" / "out"
        with staged_output_dir(final, overwrite=False) as staged:
            (staged / "f").write_text("1")
        assert (final / "f").is_file()

    def test_refuses_existing_without_overwrite(self, tmp_path):
        final = tmp_path / "out"
        final.mkdir()
        (final / "old").write_text("keep")
        with pytest.raises(OutputExistsError, match="--overwrite") as info:
            with staged_output_dir(final, overwrite=False):
                pytest.fail("the block must not run")
        assert "\n" not in str(info.value)
        assert _listing(final) == ["old"] and _listing(tmp_path) == ["out"]

    def test_exception_mid_write_leaves_nothing(self, tmp_path):
        final = tmp_path / "out"
        with pytest.raises(Boom):
            with staged_output_dir(final, overwrite=False) as staged:
                (staged / "half.bin").write_bytes(b"x" * 100)
                raise Boom()
        assert _listing(tmp_path) == []

    def test_exception_with_overwrite_keeps_old_output(self, tmp_path):
        final = tmp_path / "out"
        final.mkdir()
        (final / "old").write_text("keep")
        with pytest.raises(Boom):
            with staged_output_dir(final, overwrite=True) as staged:
                (staged / "new").write_text("partial")
                raise Boom()
        assert _listing(final) == ["old"] and (final / "old").read_text() == "keep"
        assert _listing(tmp_path) == ["out"]

    def test_overwrite_replaces_after_completion(self, tmp_path):
        final = tmp_path / "out"
        final.mkdir()
        (final / "old").write_text("old")
        with staged_output_dir(final, overwrite=True) as staged:
            (staged / "new").write_text("new")
            assert (final / "old").exists()  # the old output is still there while writing
        assert _listing(final) == ["new"]
        assert _listing(tmp_path) == ["out"]

    def test_overwrite_replaces_a_file(self, tmp_path):
        final = tmp_path / "out"
        final.write_text("a file")
        with staged_output_dir(final, overwrite=True) as staged:
            (staged / "new").write_text("new")
        assert final.is_dir() and _listing(final) == ["new"]

    def test_permissions_are_not_mkdtemp_private(self, tmp_path):
        final = tmp_path / "out"
        with staged_output_dir(final, overwrite=False):
            pass
        assert final.stat().st_mode & 0o055  # group/other may read (0700 is mkdtemp's)


class TestStagedOutputFile:
    def test_success_and_refusal(self, tmp_path):
        final = tmp_path / "database.db"
        with staged_output_file(final, overwrite=False) as staged:
            assert not staged.exists() and staged.parent == tmp_path
            staged.write_bytes(b"db")
        assert final.read_bytes() == b"db" and _listing(tmp_path) == ["database.db"]
        with pytest.raises(OutputExistsError, match="--overwrite"):
            with staged_output_file(final, overwrite=False):
                pass
        assert final.read_bytes() == b"db"

    def test_exception_keeps_old_file(self, tmp_path):
        final = tmp_path / "database.db"
        final.write_bytes(b"old")
        with pytest.raises(Boom):
            with staged_output_file(final, overwrite=True) as staged:
                staged.write_bytes(b"half")
                raise Boom()
        assert final.read_bytes() == b"old" and _listing(tmp_path) == ["database.db"]

    def test_nothing_written_is_an_error(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            with staged_output_file(tmp_path / "x.db", overwrite=False):
                pass
        assert _listing(tmp_path) == []

    def test_folder_in_the_way(self, tmp_path):
        (tmp_path / "d").mkdir()
        with pytest.raises(OutputExistsError, match="folder"):
            with staged_output_file(tmp_path / "d", overwrite=True):
                pass
