"""Tracks: loading, geometry, Frenet conversion, racing line."""

from pathlib import Path

import numpy as np
import pytest

from racellm_env.tracks import BUILTIN_TRACKS, TrackError, load_track, read_csv


@pytest.mark.parametrize("name", BUILTIN_TRACKS)
def test_builtin_tracks_have_the_documented_scale(name):
    track = load_track(name)
    width = track.w_left + track.w_right
    assert np.allclose(width, 1.5)
    if name == "grand_tour":
        assert 80 <= track.length <= 90
        radii = 1 / np.abs(track.centreline.curvature)
        assert radii.min() < 2.0  # a tight hairpin
        assert np.mean(radii > 10) > 0.2  # and fast sections
    else:
        assert 25 <= track.length <= 35


@pytest.mark.parametrize("name", BUILTIN_TRACKS)
def test_racing_line_stays_inside_the_bounds_with_lower_peak_curvature(name):
    track = load_track(name)
    line = track.racing_line
    assert np.all(line.d_left > 0.35) and np.all(line.d_right > 0.35)
    assert np.abs(line.path.curvature).max() < np.abs(track.centreline.curvature).max()
    assert np.all(line.speed > 0) and line.speed.max() <= 7.0 + 1e-9


def test_speed_profile_respects_the_friction_limits():
    line = load_track("grand_tour").racing_line
    lateral = line.speed**2 * np.abs(line.path.curvature)
    assert lateral.max() <= 5.5 + 1e-6
    ds = line.path.length / len(line.speed)
    accel = np.diff(line.speed**2) / (2 * ds)
    assert accel.max() <= 4.0 + 1e-6 and accel.min() >= -5.0 - 1e-6


def test_frenet_round_trip():
    path = load_track("grand_tour").centreline
    rng = np.random.default_rng(0)
    s = rng.uniform(0, path.length, 200)
    n = rng.uniform(-0.7, 0.7, 200)
    x, y = path.to_cartesian(s, n)
    s2, n2 = path.to_frenet(x, y)
    ds = np.angle(np.exp(1j * 2 * np.pi * (s2 - s) / path.length)) * path.length / (2 * np.pi)
    assert np.abs(ds).max() < 2e-3 and np.abs(n2 - n).max() < 2e-3


def test_on_track_matches_the_widths():
    track = load_track("training_ring")
    s = np.linspace(0, track.length, 50, endpoint=False)
    inside = track.centreline.to_cartesian(s, 0.7)
    outside = track.centreline.to_cartesian(s, -0.8)
    assert track.on_track(*inside).all()
    assert not track.on_track(*outside).any()


def write(tmp_path: Path, rows: list[tuple], header: str = "# x_m,y_m,w_tr_right_m,w_tr_left_m") -> Path:
    path = tmp_path / "track.csv"
    path.write_text("\n".join([header, *(",".join(str(v) for v in row) for row in rows)]) + "\n")
    return path


def circle(n=40, radius=6.0, width=0.8):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [(radius * np.cos(a), radius * np.sin(a), width, width) for a in t]


def test_user_csv_loads_and_repeated_first_point_is_dropped(tmp_path):
    rows = circle()
    track = read_csv(write(tmp_path, [*rows, rows[0]]))
    assert track.length == pytest.approx(2 * np.pi * 6.0, rel=1e-3)
    assert load_track(str(write(tmp_path, rows))).length == pytest.approx(track.length)


@pytest.mark.parametrize(
    "rows, message",
    [
        (circle()[:25], "is open"),
        (circle(n=6), "at least 10"),
        ([(x, y, -0.5 if i == 3 else w, wl) for i, (x, y, w, wl) in enumerate(circle())], "must be positive"),
        (
            [
                (6 * np.cos(a), 3 * np.sin(2 * a), 0.3, 0.3)
                for a in np.linspace(0, 2 * np.pi, 40, endpoint=False)
            ],
            "crosses itself",
        ),
        (circle(radius=1.0, width=1.2), "folds over itself"),
        ([(1, 2, 3)] * 12, "expected 4 columns"),
    ],
)
def test_malformed_tracks_fail_with_the_reason(tmp_path, rows, message):
    with pytest.raises(TrackError, match=message):
        read_csv(write(tmp_path, rows))


def test_non_numeric_and_missing_files(tmp_path):
    rows = circle()
    path = write(tmp_path, rows)
    path.write_text(path.read_text() + "1.0,abc,0.5,0.5\n")
    with pytest.raises(TrackError, match="non-numeric"):
        read_csv(path)
    with pytest.raises(TrackError, match="does not exist"):
        read_csv(tmp_path / "missing.csv")
    with pytest.raises(TrackError, match="unknown track"):
        load_track("monza")


def test_a_csv_that_is_not_utf8_fails_naming_the_file_and_line(tmp_path):
    path = write(tmp_path, circle())
    path.write_bytes(path.read_bytes() + b"1.0,\xff\xfe,0.5,0.5\n")
    with pytest.raises(TrackError, match=r"track\.csv:42: not UTF-8 text \(byte 0xff at offset \d+\)"):
        load_track(path)


def test_tracks_load_from_paths_and_an_edited_csv_is_read_again(tmp_path, monkeypatch):
    from racellm_env.closed_loop import closed_loop

    path = write(tmp_path, circle(radius=6.0))
    assert load_track(path) is load_track(str(path))  # a pathlib.Path or a str, one cached track
    assert load_track(path).length == pytest.approx(2 * np.pi * 6.0, rel=1e-3)
    monkeypatch.setenv("RACELLM_COMPILE", "0")  # no C compiler run for these throwaway tracks
    first = closed_loop(path)
    write(tmp_path, circle(radius=7.0))  # edited in place, same process
    assert load_track(path).length == pytest.approx(2 * np.pi * 7.0, rel=1e-3)
    assert closed_loop(path) is not first and closed_loop(path).track is load_track(path)
    with pytest.raises(TrackError, match=r"a track is a built-in name or a \.csv path, got 3"):
        load_track(3)
