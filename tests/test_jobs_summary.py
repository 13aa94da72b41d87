"""The summary picture's title says what the final guard kept, the plain twin included."""

import json
from pathlib import Path

from dualdiff3d_ns.jobs.summary import TITLE_CHARS_PER_INCH, summary_lines, wrapped_title

METRICS = {"psnr": 37.85, "ssim": 0.986, "lpips": 0.004}
DEMO = Path(__file__).resolve().parents[1] / "docs" / "experiments" / "2026-12-21-sample-demo-rro_summary.json"


def test_a_run_that_ends_as_its_plain_twin_says_so():
    rro = json.loads(DEMO.read_text())  # the committed demo run: the twin won 37.60 to 33.98
    title = summary_lines(METRICS, rro)
    assert "final guard kept the plain twin (validation score 37.60 vs the loop's 33.98" in title
    assert "ends as plain 3DGS" in title and "last scene" not in title


def test_a_run_that_keeps_the_loop_names_the_scene():
    rro = {"rounds": 3, "accepted_views": 4, "rejected_views": 2, "rollbacks": 1,
           "final_guard": {"kept": "best", "best_step": 120, "final_score": 20.0, "best_score": 21.5, "views": "held-out",
                           "plain_twin": {"kept": "rro", "twin_score": 19.0, "rro_score": 21.5}}}
    title = summary_lines(METRICS, rro)
    assert "final guard kept the scene of step 120 (20.00 vs best 21.50" in title and "twin" not in title


def test_a_twin_kept_by_a_loss_bound_names_psnr_and_lpips():
    """The twin's rule asks for each number, so a twin may win with a lower score: the title then gives both numbers."""
    twin = {"kept": "plain twin", "twin_score": 13.94, "rro_score": 14.19, "twin_psnr": 17.555, "rro_psnr": 17.320,
            "twin_lpips": 0.3613, "rro_lpips": 0.3133}
    rro = {"rounds": 4, "accepted_views": 16, "rejected_views": 0, "rollbacks": 0,
           "final_guard": {"kept": "final", "best_step": 150, "final_score": 14.19, "best_score": 14.0,
                           "views": "held-out", "plain_twin": twin}}
    title = summary_lines(METRICS, rro)
    assert "validation PSNR 17.55 / LPIPS 0.361 vs the loop's 17.32 / LPIPS 0.313 on held-out views" in title
    assert "ends as plain 3DGS" in title


def test_a_long_title_is_wrapped_to_the_figure_width_and_keeps_every_word():
    """The demo's plain-twin line is about 240 characters: drawn as one line it ran off both edges of the picture."""
    rro = json.loads(DEMO.with_name("2026-12-25-sample-demo-rro_summary.json").read_text())  # the committed demo run
    text = "outputs/sample/dualdiff3d/demo\n" + summary_lines(METRICS, rro)
    width = 9.6  # inches: the picture of a run with a pseudo-view row (three columns of 3.2 in)
    title = wrapped_title(text, width)
    assert max(len(line) for line in text.splitlines()) > TITLE_CHARS_PER_INCH * width  # this one needs wrapping
    assert all(len(line) <= TITLE_CHARS_PER_INCH * width for line in title.splitlines())
    assert title.split() == text.split() and len(title.splitlines()) > len(text.splitlines())
