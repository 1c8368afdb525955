"""The pairs sweep and the chained updates: their stages, names and folders (nothing run)."""

from pathlib import Path

import chain as chain_script  # trainers/chain.py (pytest's pythonpath)
import pairs as pairs_script  # trainers/pairs.py (pytest's pythonpath)
import pytest
from hydra import compose, initialize_config_dir

from torchrl_stitch import prerequisites
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.stages import order

ROOT = Path(__file__).resolve().parents[1]


def config(name, *overrides):
    register_resolvers()
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        return compose(name, overrides=list(overrides))


def test_the_pairs_sweep_fits_and_drives_every_point_in_its_own_folder(tmp_path):
    cfg = config("pairs", f"root={tmp_path}", "cases=[case5]", "pairs=[64,null]")
    stages = pairs_script.make_stages(cfg)
    fits = [s for (p, what), s in stages.items() if what == "stitch"]
    assert [s.config.get("n_pairs") for s in fits] == [64, None, 64, None, None, None, None]
    assert len({s.output for s in stages.values()}) == len(stages)  # no two share a folder
    assert all(Path(cfg.out_dir) in s.output.parents for s in fits)
    lam = [s for (p, what), s in stages.items() if what == "stitch" and p.align_weight == 0.0]
    assert lam[0].config["conv.align_weight"] == 0.0 and lam[0].config["stitcher"] == "conv"
    drive = stages[pairs_script.Point("case5", "linear", 64), "eval"]
    assert drive.paths["stitcher_checkpoint"] == str(
        stages[pairs_script.Point("case5", "linear", 64), "stitch"].output / "stitcher"
    )
    assert "native/m1" in drive.needs and "pairs/case5/linear/m64" in drive.needs
    order(prerequisites.with_prerequisites(cfg, stages.values()))  # a graph that sorts


def test_smallest_m_keeping_95_percent():
    rows = [
        {"pairs": 64, "all_pairs": False, "miou": 0.5},
        {"pairs": 128, "all_pairs": False, "miou": 0.68},
        {"pairs": 600, "all_pairs": True, "miou": 0.7},
    ]
    assert pairs_script.smallest_keeping(rows, "miou") == 128  # 0.68 >= 0.95 * 0.7
    for r, d in zip(rows, (0.2, 0.104, 0.1), strict=True):
        r["d_A"] = d
    assert pairs_script.smallest_keeping(rows, "d_A") == 128  # 0.104 <= 0.1 / 0.95


def test_the_chain_composes_its_links_newest_first(tmp_path):
    cfg = config("chain", f"root={tmp_path}", "chain=[m4,m3,m2,m1]")
    stages, plans = chain_script.make_stages(cfg)
    links = [stages["link", i].output / "stitcher" for i in range(3)]  # m4->m3, m3->m2, m2->m1
    assert plans[1]["composed"] == links[2:] == plans[1]["direct"]  # one step: the same map
    assert plans[2]["composed"] == links[1:] and plans[3]["composed"] == links
    assert stages["direct_fit", 3].name == "chain/case3/linear"  # m4 -> m1 is a case
    assert stages["composed", 2].paths["stitcher_checkpoint"] == [str(p) for p in links[1:]]
    unique = {s.name: s for s in stages.values()}
    order(prerequisites.with_prerequisites(cfg, unique.values()))


def test_a_chain_needs_two_updates():
    with pytest.raises(ValueError, match="at least three models"):
        chain_script.check_cfg(config("chain", "chain=[m2,m1]"))


def point(stitcher, pairs, all_pairs, miou, d_a, ds, align_weight=None) -> dict:
    """One row of the pairs sweep, as :func:`pairs.point_rows` writes it (case 1)."""
    return {
        "case": "case1",
        "stitcher": stitcher,
        "pairs": pairs,
        "all_pairs": all_pairs,
        "align_weight": align_weight,
        "miou": miou,
        "d_A": d_a,
        "ds": ds,
    }


def test_the_pairs_table_has_one_row_per_m(tmp_path):
    cfg = config("pairs", "cases=[case1]", "stitchers=[linear]", "pairs=[16,64,null]")
    rows = [
        point("linear", m, m == 622, 0.7, d, 50.0) for m, d in ((16, 0.2), (64, 0.1), (622, 0.099))
    ]
    rows.append(point("conv", 622, True, 0.5, 0.5, 20.0, align_weight=0.0))
    text, smallest = pairs_script.tables(cfg, rows)
    sweep = text.split("## conv")[0]
    assert [
        line.split(" | ")[2] for line in sweep.splitlines() if line.startswith("| case1 | linear")
    ] == ["16", "64", "622"]
    assert smallest == {"case1/linear": {"miou": 16, "d_A": 64, "ds": 16}}
    assert "| case1 | 0 | 0.500 | 0.500 | 20.0 |" in text  # the lambda table
    assert "without pairs" not in text
    assert pairs_script.figure(tmp_path / "pairs.png", cfg, rows).stat().st_size > 0


def test_the_pairs_table_says_what_m_counts_for_an_unpaired_stitcher():
    cfg = config("pairs", "cases=[case1]", "stitchers=[decoder_pseudo]", "align_weights=[]")
    rows = [point("decoder_pseudo", m, m == 2260, 0.7, 0.6, 30.0) for m in (256, 2260)]
    text, _ = pairs_script.tables(cfg, rows)
    assert "(decoder_pseudo), m counts their new-side frames" in text
    assert "against lambda" not in text  # no lambda swept: no empty table
