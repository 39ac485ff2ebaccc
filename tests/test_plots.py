"""Each plot writes a valid PNG and draws what it says it draws."""
import csv
import struct

import numpy as np
import pytest

from tools.plots import (STRUYS_LABELS, plot_fault_comparison, plot_overlay, plot_session,
                         plot_stimulation_profile)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# MODEL.md, "Disturbances and noise": the Struys profile (min, delta BIS).
STRUYS_POINTS = [
    (0, 0), (9.9, 0), (10, 20), (12, 20), (13, 0), (19.9, 0), (20.2, 20), (21, 20),
    (21.5, 0), (26, -20), (27, 20), (28, 10), (36, 10), (37, 30), (37.5, 30), (38, 10),
    (41, 10), (41.5, 30), (42, 30), (43, 10), (47, 10), (47.5, 30), (50, 30), (51, 10),
    (56, 10), (56.5, 0),
]


def png_size(path):
    """(width, height) from the IHDR chunk, after checking the signature."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert len(data) > 5000  # a drawn figure, not an empty image
    return width, height


def session_trend(commanded_differs=True):
    t = np.arange(0.0, 600.0)
    bis_true = 50 + 45 * np.exp(-t / 100)
    bis_measured = bis_true + 1.0
    bis_measured[100:120] = np.nan  # sensor off
    rate = np.where(t < 200, 50.0, 10.0)
    alarms = np.array([""] * t.size, dtype=object)
    alarms[100:120] = "BIS_NO_SIGNAL"
    return {
        "t_s": t,
        "bis_true": bis_true,
        "bis_measured": bis_measured,
        "rate_mg_min": rate,
        "rate_cmd_mg_min": rate + (0.3 if commanded_differs else 0.0),
        "alarms": alarms.astype(str),
        "phase": np.where(t < 300, "induction", "maintenance"),
    }


def legend_texts(ax):
    return [text.get_text() for text in ax.get_legend().get_texts()]


def test_plot_session(tmp_path):
    out = tmp_path / "session.png"
    fig = plot_session(session_trend(), out, title="Nominal patient")
    width, height = png_size(out)
    assert width > 600 and height > 400
    ax_bis, ax_rate = fig.axes
    assert legend_texts(ax_bis) == [
        "40-60 band", "target 50", "BIS true (patient)", "BIS measured (monitor)", "alarm raised",
    ]
    assert legend_texts(ax_rate) == ["delivered by the pump", "commanded by the controller"]
    assert "BIS" in ax_bis.get_ylabel()
    assert "mg/min" in ax_rate.get_ylabel()
    assert "min" in ax_rate.get_xlabel()
    assert fig.get_suptitle() == "Nominal patient"
    # Time in minutes: the last sample (599 s) at 9.98 min.
    measured = next(l for l in ax_bis.get_lines() if l.get_label() == "BIS measured (monitor)")
    assert measured.get_xdata()[-1] == pytest.approx(599 / 60)
    # Both phases named; the boundary at 5 min drawn on both axes.
    assert {t.get_text().strip() for t in ax_bis.texts} == {"induction", "maintenance"}
    for ax in (ax_bis, ax_rate):
        assert any(np.allclose(l.get_xdata(), 5.0) for l in ax.get_lines())
    # One alarm onset (t = 100 s).
    alarm = next(l for l in ax_bis.get_lines() if l.get_label() == "alarm raised")
    assert list(alarm.get_xdata()) == pytest.approx([100 / 60])


def test_plot_session_hides_commanded_rate_when_equal_and_reads_a_path(tmp_path):
    trend = session_trend(commanded_differs=False)
    path = tmp_path / "trend.csv"
    names = list(trend)
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        for i in range(trend["t_s"].size):
            writer.writerow(["" if isinstance(trend[n][i], float) and np.isnan(trend[n][i])
                             else trend[n][i] for n in names])
    fig = plot_session(path, tmp_path / "s.png")
    assert legend_texts(fig.axes[1]) == ["delivered by the pump"]
    measured = next(l for l in fig.axes[0].get_lines() if l.get_label().startswith("BIS measured"))
    assert np.isnan(measured.get_ydata()[110])  # the empty cell is a gap
    assert fig.get_suptitle()  # a default title


def overlay_trends():
    t = np.arange(0.0, 600.0)
    return {
        n: {
            "t_s": t,
            "bis_measured": 50 + 45 * np.exp(-t / (60 + 10 * n)),
            "rate_mg_min": np.full(t.size, 2.0 * n),
            "phase": np.where(t < 300, "induction", "maintenance"),
        }
        for n in range(1, 14)
    }


def patient_lines(ax):
    labels = {str(n) for n in range(1, 13)} | {"13 (nominal)"}
    return {l.get_label(): l for l in ax.get_lines() if l.get_label() in labels}


@pytest.mark.parametrize("quantity", ["bis", "rate"])
def test_plot_overlay(tmp_path, quantity):
    out = tmp_path / f"overlay_{quantity}.png"
    fig = plot_overlay(overlay_trends(), out, quantity=quantity)
    png_size(out)
    (ax,) = fig.axes
    lines = patient_lines(ax)
    assert len(lines) == 13
    assert lines["9"].get_linestyle() == "--"
    assert all(l.get_linestyle() == "-" for name, l in lines.items() if name != "9")
    assert legend_texts(ax) == [str(n) for n in range(1, 13)] + ["13 (nominal)"]
    assert "dashed" in ax.get_title()
    if quantity == "bis":
        assert "BIS" in ax.get_ylabel()
    else:
        assert "mg/min" in ax.get_ylabel()
        # A step line keeps the rate's value: patient 5 at 10 mg/min.
        assert set(np.asarray(lines["5"].get_ydata())) == {10.0}


def test_plot_overlay_one_phase_counts_time_from_its_start(tmp_path):
    fig = plot_overlay(overlay_trends(), tmp_path / "o.png", phase="maintenance", title="T")
    line = patient_lines(fig.axes[0])["1"]
    assert line.get_xdata()[0] == 0.0
    assert line.get_xdata()[-1] == pytest.approx(299 / 60)
    assert fig.axes[0].get_title() == "T"


def test_plot_overlay_refuses_an_unknown_quantity(tmp_path):
    with pytest.raises(ValueError, match="quantity.*bis, rate"):
        plot_overlay(overlay_trends(), tmp_path / "o.png", quantity="ce")


def test_plot_stimulation_profile_from_points(tmp_path):
    out = tmp_path / "profile.png"
    fig = plot_stimulation_profile(STRUYS_POINTS, out)
    png_size(out)
    (ax,) = fig.axes
    (profile,) = [l for l in ax.get_lines() if l.get_label() == "stimulation added to BIS"]
    assert np.max(profile.get_ydata()) == 30 and np.min(profile.get_ydata()) == -20
    letters = {t.get_text(): t for t in ax.texts}
    assert sorted(letters) == list("ABCDEFGH")
    # Each letter sits just above its segment: A over the +20 plateau at 10-12 min,
    # E over the +30 stimulus at 37 min, D over the +10 plateau.
    assert letters["A"].get_position()[1] == pytest.approx(21.5)
    assert letters["E"].get_position()[1] == pytest.approx(31.5)
    assert letters["D"].get_position()[1] == pytest.approx(11.5)
    # The key explaining the letters is on the figure.
    key = " ".join(t.get_text() for t in fig.texts)
    assert "laryngoscopy" in key and "withdrawal" in key
    assert "min" in ax.get_xlabel() and "BIS" in ax.get_ylabel()


def test_plot_stimulation_profile_from_a_callable_without_labels(tmp_path):
    def step_at_20_min(t_s):
        return 10.0 if t_s >= 20 * 60 else 0.0

    out = tmp_path / "p.png"
    fig = plot_stimulation_profile(step_at_20_min, out, labels=None, duration_min=30)
    png_size(out)
    (ax,) = fig.axes
    (profile,) = [l for l in ax.get_lines() if l.get_label() == "stimulation added to BIS"]
    x, y = np.asarray(profile.get_xdata()), np.asarray(profile.get_ydata())
    assert x[-1] == pytest.approx(30.0)
    assert set(y[x < 20]) == {0.0} and set(y[x >= 20]) == {10.0}
    assert len(ax.texts) == 0
    assert set(STRUYS_LABELS) == set("ABCDEFGH")


def test_plot_stimulation_profile_of_the_emulators_struys_profile(tmp_path):
    # The patient emulator's profile is a callable t_s -> delta; drawn with the labels.
    from emulators.disturbance import disturbance

    fig = plot_stimulation_profile(disturbance("realistic"), tmp_path / "p.png")
    (ax,) = fig.axes
    (profile,) = [l for l in ax.get_lines() if l.get_label() == "stimulation added to BIS"]
    x, y = np.asarray(profile.get_xdata()), np.asarray(profile.get_ydata())
    # Same curve as the breakpoints of MODEL.md, sampled every second.
    expected = np.interp(x, *np.array(STRUYS_POINTS, dtype=float).T)
    np.testing.assert_allclose(y, expected, atol=1e-9)
    assert sorted(t.get_text() for t in ax.texts) == list("ABCDEFGH")


def test_plot_fault_comparison_draws_both_runs_the_fault_and_the_window(tmp_path):
    with_fault = session_trend()
    without = session_trend()
    without["bis_true"] = without["bis_true"] - 3.0
    without["rate_mg_min"] = without["rate_mg_min"] + 5.0
    out = tmp_path / "fault.png"
    fig = plot_fault_comparison(with_fault, without, out, fault_spans=[(300.0, 330.0)],
                                window=(300.0, 599.0), title="occlusion")
    width, height = png_size(out)
    assert width > 600 and height > 400
    ax_bis, ax_rate = fig.axes
    assert fig.get_suptitle() == "occlusion"
    assert legend_texts(ax_bis) == ["40-60 band", "target 50", "BIS (patient) without the fault",
                                    "BIS (patient) with the fault", "fault"]
    assert legend_texts(ax_rate) == ["delivered without the fault", "delivered with the fault"]
    lines = {l.get_label(): l for l in ax_bis.get_lines()}
    # the patient's BIS of each run, in seconds
    np.testing.assert_allclose(lines["BIS (patient) with the fault"].get_ydata(), with_fault["bis_true"])
    np.testing.assert_allclose(lines["BIS (patient) without the fault"].get_ydata(), without["bis_true"])
    assert lines["BIS (patient) with the fault"].get_xdata()[-1] == 599.0
    assert "(s)" in ax_rate.get_xlabel()
    # the fault shaded on both panels, the window's edges marked on both
    for ax in (ax_bis, ax_rate):
        spans = [(p.get_x(), p.get_x() + p.get_width()) for p in ax.patches]
        assert spans == ([(0, 1)] if ax is ax_bis else []) + [(300.0, 330.0)]   # the band, the fault
        edges = [l.get_xdata()[0] for l in ax.get_lines() if l.get_linestyle() == ":"]
        assert sorted(edges) == [300.0, 599.0]
    # the axis starts 300 s before the fault
    assert ax_rate.get_xlim() == (0.0, 599.0)
    # without a baseline: the fault's run alone
    fig = plot_fault_comparison(with_fault, None, tmp_path / "alone.png", fault_spans=[(400.0, 430.0)])
    assert legend_texts(fig.axes[0])[2:] == ["BIS (patient) with the fault", "fault"]
    assert fig.axes[1].get_xlim() == (100.0, 599.0)
