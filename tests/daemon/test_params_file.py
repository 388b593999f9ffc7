"""The daemon's saved MAVLink parameter file (MAV_CMD_PREFLIGHT_STORAGE) is checked whole
before a value is applied: one line naming the file and the key (issue #16; load_file
used to skip whatever it could not read, silently)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.daemon import params as P


def _saved(tmp_path: Path) -> Path:
    return P.save(tmp_path / "params.toml", P.initial_values(None))


def _edit(tmp_path: Path, old: str, new: str) -> Path:
    p = _saved(tmp_path)
    text = p.read_text()
    assert old in text, old
    p.write_text(text.replace(old, new, 1))
    return p


BAD = [
    ("lambda3 = 729.0", "lambda3 = 1e9", "controller.single_loop.lambda3", "outside"),
    ("lambda3 = 729.0", "lambda3 = 7000.0", "controller.single_loop.lambda3", "Hurwitz"),
    ("lambda3 = 729.0", 'lambda3 = "729"', "controller.single_loop.lambda3", "a number"),
    ("lambda3 = 729.0", "lambda3 = nan", "controller.single_loop.lambda3", "finite"),
    ("lambda3 = 729.0", "lambda3 = true", "controller.single_loop.lambda3", "a number"),
    ("lambda3 = 729.0", "lambda3 = 729.0\nlambda9 = 1.0", "controller.single_loop.lambda9",
     "not a MAVLink parameter"),
    ("volume_min_m = [-0.15", "volume_min_m = [0.2", "safety.volume_min_m[0]", "SAF_VMAX_X"),
    ("tilt_max_deg = 60.0", "tilt_max_deg = 20.0", "limits.tilt_max_rad", "SAF_TILT_DEG"),
    ("tilt_max_deg = 60.0", "tilt_max_deg = 999.0", "safety.tilt_max_deg", "outside"),
    ("land_speed_m_s = 0.05", "land_speed_m_s = -1.0", "mavlink.land_speed_m_s", "outside"),
]


@pytest.mark.parametrize("old, new, key, says", BAD, ids=[f"{k}:{s}" for _, _, k, s in BAD])
def test_a_bad_params_file_is_one_line_naming_file_and_key(
        tmp_path: Path, old: str, new: str, key: str, says: str) -> None:
    p = _edit(tmp_path, old, new)
    with pytest.raises(P.ParamsFileError) as e:
        P.load_file(p)
    msg = str(e.value)
    assert msg.startswith(f"params file {p}: key '{key}': ") and says in msg, msg
    assert "\n" not in msg


def test_unreadable_params_files(tmp_path: Path) -> None:
    for name, data, says in (("t.toml", b"[controller\n", "not valid TOML"),
                             ("b.toml", b"\xff\xfe", "not UTF-8"),
                             ("k.toml", b"[safety]\nK_tau = [1.0, 2.0]\n",
                              "not a MAVLink parameter")):
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(P.ParamsFileError, match=says) as e:
            P.load_file(p)
        assert str(p) in str(e.value) and "\n" not in str(e.value)
    p = _edit(tmp_path, "K_tau = [", "K_tau = [1e-8, ")
    with pytest.raises(P.ParamsFileError, match=r"K_tau': expected a list of 3"):
        P.load_file(p)


def test_a_good_file_loads_every_parameter(tmp_path: Path) -> None:
    assert P.load_file(_saved(tmp_path)) == pytest.approx(P.initial_values(None))
