"""Bad bags not covered elsewhere (issue #7): truncated storage files, profiles with no
encoder overlap, conflicting repeated encoder stamps — each refused with one line by the
reader and by ``iabc calibrate`` (exit 2), nothing written."""

from __future__ import annotations

import re

import pytest

from iabc_ros.io.bag import read_cell_bag
from iabc_ros.cli.parser import main
from iabc_ros.core.errors import IabcError, SyncError
from iabc_ros.app.inputs import load_cell_points

from fixtures_bags import EPOCH, MS, make_encoders, make_scan, raw_bag, simple_messages

R_CAL = "0.0099969"


def one_line_error(capsys, argv, pattern):
    code = main(["-q", *map(str, argv)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("iabc: error: ") and re.search(pattern, lines[0]), lines[0]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("keep", [0.0, 0.3, 0.7, 0.97])
def test_truncated_bag(tmp_path, capsys, storage, keep):
    from iabc_ros.io.bag import write_cell_bag

    bag = write_cell_bag(tmp_path / "b", make_scan(n=40), make_encoders(120), storage=storage)
    files = [p for p in bag.iterdir() if p.suffix in (".db3", ".mcap")]
    assert len(files) == 1
    data = files[0].read_bytes()
    files[0].write_bytes(data[:int(len(data) * keep)])
    try:
        scan, enc, _ = read_cell_bag([bag])
    except IabcError as exc:
        assert "\n" not in str(exc) and str(exc)
    else:  # an mcap cut at its end may still hold whole chunks: then what is read is valid
        assert storage == "mcap" and keep > 0.5
        assert scan.n_profiles <= 40 and len(enc) <= 120
        return
    out = tmp_path / "calib"
    one_line_error(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out],
                   r"(?i)bag|truncat|corrupt|cannot|no messages|empty")
    assert not out.exists()


def test_profiles_without_encoder_overlap(tmp_path, capsys):
    late = [EPOCH + 500 * MS + k * MS for k in range(30)]  # encoders start after the scan
    bag = raw_bag(tmp_path / "b", simple_messages(enc_times=late))
    read_cell_bag([bag])  # readable ...
    with pytest.raises(SyncError, match="no profile overlaps the encoder record"):
        load_cell_points([bag])  # ... but nothing can be synchronised
    out = tmp_path / "calib"
    one_line_error(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out],
                   "no profile overlaps the encoder record")
    assert not out.exists()


def test_conflicting_repeated_encoder_stamps(tmp_path, capsys):
    times = [EPOCH + k * MS for k in range(30)]
    times[11] = times[10]  # the same stamp twice, different positions
    bag = raw_bag(tmp_path / "b", simple_messages(enc_times=times))
    with pytest.raises(SyncError, match="(?i)repeat|same stamp|conflict"):
        read_cell_bag([bag])
    out = tmp_path / "calib"
    one_line_error(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out],
                   "(?i)repeat|same stamp|conflict")
    assert not out.exists()
