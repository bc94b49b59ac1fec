"""``python -m pedpnp.train data=ucy`` on a folder with a bad track file exits 4 with one
``data error:`` line naming the file and line (the datamodule parses the files when built)."""

from __future__ import annotations

import shutil

import pytest
from tests.helpers.paths import UCY
from tests.integration.test_data_errors import _assert_one_data_error, _run

FILES = ["crowds_zara01.txt", "crowds_zara02.txt", "crowds_zara03.txt"]
FILES += ["students001.txt", "students003.txt"]

#: name -> (row appended to students003.txt, message fragment after ``file:line: ``)
BAD_ROWS = {
    "off-lattice frame": ("5\t1.0\t9.0\t6.0", "frame id 5 is not on the file's step 10"),
    "duplicate row": ("0.0\t1.0\t9.5\t6.5", "pedestrian 1 at frame 0 is already on line 1"),
}


@pytest.mark.parametrize("case", list(BAD_ROWS))
def test_train_on_a_bad_ucy_file_exits_4_with_one_line(tmp_path, case):
    root = tmp_path / "tracks"
    root.mkdir()
    for name in FILES:
        shutil.copy(UCY / name, root / name)
    bad = root / "students003.txt"
    text = bad.read_text()
    row, fragment = BAD_ROWS[case]
    bad.write_text(text.rstrip("\n") + "\n" + row + "\n")
    line = len(text.rstrip("\n").split("\n")) + 1
    proc = _run(
        tmp_path, "pedpnp.train", "data=ucy", "scale=smoke", f"data.root={root}", "logger=csv"
    )
    _assert_one_data_error(proc, f"{bad}:{line}: {fragment}", only=False)
