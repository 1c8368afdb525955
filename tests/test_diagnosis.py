"""The stitchability verdict's statistics, against hand computations."""

import pytest

from torchrl_stitch.diagnosis import calibrate, predict, ranks, spearman, verdict


def test_ranks_average_ties():
    assert ranks([10, 30, 20, 20]).tolist() == [1.0, 4.0, 2.5, 2.5]


def test_spearman_against_a_hand_computation():
    # x ranks 1..5, y ranks 2, 1, 4, 3, 5: d^2 = 1 + 1 + 1 + 1 + 0 = 4, rho = 1 - 6*4/(5*24)
    assert spearman([1, 2, 3, 4, 5], [20, 10, 40, 30, 50]) == pytest.approx(0.8)
    assert spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    # with ties: ranks x 1.5 1.5 3 4, y 1 2 3 4 -> Pearson of the ranks
    rx, ry = [1.5, 1.5, 3, 4], [1, 2, 3, 4]
    mx, my = sum(rx) / 4, sum(ry) / 4
    cov = sum((a - mx) * (b - my) for a, b in zip(rx, ry, strict=True))
    var = (sum((a - mx) ** 2 for a in rx) * sum((b - my) ** 2 for b in ry)) ** 0.5
    assert spearman([5, 5, 6, 7], [1, 2, 3, 4]) == pytest.approx(cov / var)
    with pytest.raises(ValueError, match="at least 3 pairs"):
        spearman([1, 2], [1, 2])
    with pytest.raises(ValueError, match="constant"):
        spearman([1, 1, 1], [1, 2, 3])


def test_calibration_picks_the_signal_that_ranks_best_and_predicts_on_its_line():
    rows = [
        {"ds_kept": k, "d_A": 1 - k, "cka": c, "miou": None, "stitcher": s}
        for k, c, s in (
            (0.2, 0.5, "conv"),
            (0.5, 0.9, "linear"),
            (0.8, 0.7, "policy"),
            (1.0, 0.8, "policy"),
        )
    ]
    result = calibrate(rows)
    assert result["best"] == "d_A" and result["correlations"]["d_A"]["spearman"] == -1.0
    assert "miou" not in result["correlations"]  # no row has it
    assert result["line"]["slope"] == pytest.approx(-1.0)
    assert predict(result, {"d_A": 0.25}) == pytest.approx(0.75)
    assert result["by_stitcher"]["policy"] == {"ds_kept": 0.9, "rows": 2}
    assert "is enough" in verdict(0.95, result["by_stitcher"])
    assert "policy recommended (it kept 90 %" in verdict(0.5, result["by_stitcher"], min_rows=2)
    assert "no stitcher kept clearly more" in verdict(0.5, result["by_stitcher"])  # 2 rows
    close = {"linear": {"ds_kept": 0.73, "rows": 9}, "conv_ls": {"ds_kept": 0.74, "rows": 9}}
    assert "linear is the cheapest repair measured" in verdict(0.5, close)  # within the margin


def test_driven_rows_pair_a_stitched_run_with_its_fit_and_native_and_skip_stale_folders(
    tmp_path,
):
    """A row: the evaluation's DS over its native stack's on the same routes, its stitcher's
    offline signals; the same evaluation moved aside as stale is not read again."""
    import json

    import diagnose  # trainers/diagnose.py

    from torchrl_stitch.layout import native_downstream_dir

    def write(folder, metrics):
        folder.mkdir(parents=True)
        (folder / "metrics.json").write_text(json.dumps(metrics))

    routes = [{"route_seed": 7}, {"route_seed": 8}]
    sac = tmp_path / "sac"
    native = native_downstream_dir(sac, "m1", "full", "discrete", 0)
    write(native, {"driving": {"ds": {"mean": 90.0}, "routes": routes}})
    fit = tmp_path / "stitch" / "case1_linear"
    write(fit, {"case": "case1", "stitcher": "linear", "n_pairs": 64,
                "alignment": {"cka_stitched": 0.9, "relative_residual": 0.2},
                "alignment_table": {"stitched": 0.8}})  # fmt: skip
    evaluation = {
        "transform": "stitched", "mode": "eval", "d_A": {"total_variation": 0.1},
        "perception": {"stitcher": str(fit / "stitcher.safetensors")},
        "config": {"sac_root": str(sac), "native": "m1", "preset": {"name": "full"},
                   "env": {"action": "discrete", "seed": 0}},
        "driving": {"ds": {"mean": 45.0}, "routes": routes},
    }  # fmt: skip
    write(sac / "eval_linear", evaluation)
    write(sac / "eval_linear.stale-0123456789abcdef", evaluation)
    rows = diagnose.driven_rows(tmp_path)
    assert [(r["run"], r["ds_kept"], r["miou"]) for r in rows] == [
        (str(sac / "eval_linear"), 0.5, 0.8)
    ]
