"""The diagnosis study's decision rule (docs/results/stamp-diagnosis.md) on synthetic runs: the shared-code check, the
first rung that drops, the teacher and time winners with today's default kept inside the noise, and "pending"
wherever a run the rule reads has not finished."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("stamp_diagnosis", Path(REPO) / "scripts" / "stamp_diagnosis.py")
diag = importlib.util.module_from_spec(spec)
sys.modules["stamp_diagnosis"] = diag  # its dataclasses look their module up
spec.loader.exec_module(diag)

TASKS, SEEDS = ["a", "b", "c"], [0, 1]


def variant(name: str, mse: float, successes: int, spread: float = 0.01) -> list:
    """6 runs: MSE around `mse` (the same offsets per (task, seed) for every variant), `successes` of 20 each."""
    runs = []
    for i, (t, s) in enumerate((t, s) for t in TASKS for s in SEEDS):
        r = diag.Run(name, t, s, curve=[(100, mse * 2), (290, mse + spread * (i - 2.5))], successes=successes, episodes=20)
        runs.append(r)
    return runs


def ladder(**changes) -> dict:
    runs = {v: variant(v, 0.2, 10) for v in diag.LADDER}
    runs.update(changes)
    return runs


def test_the_shared_code_check_needs_identical_numbers():
    runs = ladder()
    assert diag.shared_code_check(runs) == "reproduced"
    runs["r01-stamp-path"] = variant("r01-stamp-path", 0.2 + 1e-4, 10)
    assert diag.shared_code_check(runs).startswith("DIFFERS")
    runs["r07-time"] = variant("r07-time", 0.30, 10)  # a drop that would otherwise be named
    text = diag.tables(runs, _cfg(), "abc")  # rule 0: no other verdict holds
    assert "**First rung that drops:** void" in text and "r07-time" not in text.split("First rung")[1].split("\n")[0]
    assert text.count("**Rule's choice:** void") == 2 and "**Inpainting:** void" in text
    runs["r01-stamp-path"][0].successes = None
    assert diag.shared_code_check(runs) == "pending"


def test_the_first_rung_that_drops_is_named_and_noise_is_not_a_drop():
    runs = ladder(**{"r05-history": variant("r05-history", 0.205, 9),  # within noise on both
                     "r07-time": variant("r07-time", 0.30, 10),  # MSE up 50 % on every pair
                     "r08-pyramid": variant("r08-pyramid", 0.30, 10),
                     "r09-gates": variant("r09-gates", 0.30, 2)})  # success 10/20 -> 2/20
    verdicts = dict(diag.ladder_verdicts(runs))
    assert verdicts["r05-history"] == "same" and verdicts["r06-points"] == "same"
    assert verdicts["r07-time"] == "drops (held-out MSE)" and verdicts["r08-pyramid"] == "same"
    assert verdicts["r09-gates"] == "drops (success)"
    assert "**First rung that drops:** r07-time" in diag.tables(runs, _cfg(), "abc")
    runs["r03-condition"][2].successes = None
    assert dict(diag.ladder_verdicts(runs))["r03-condition"] == "pending"
    assert "**First rung that drops:** r07-time so far: a rung before it is pending" in diag.tables(runs, _cfg(), "abc")


def test_a_small_mse_rise_under_ten_percent_is_not_a_drop():
    runs = ladder(**{"r04-horizon": variant("r04-horizon", 0.21, 10)})  # +5 %, on every pair (far beyond 2 se)
    assert dict(diag.ladder_verdicts(runs))["r04-horizon"] == "same"


def test_the_teacher_winner_and_todays_default_inside_the_noise():
    runs = {v: variant(v, 0.3, 4) for v in diag.TEACHERS}
    runs["t-online-dt0.1"] = variant("t-online-dt0.1", 0.15, 12)
    runs["t-stopgrad-dt0.1"] = variant("t-stopgrad-dt0.1", 0.10, 11)  # ties on success, lower MSE: the winner
    choice, why = diag.winner(runs, list(diag.TEACHERS), diag.TODAY_TEACHER)
    assert choice == "t-stopgrad-dt0.1" and "t-online-dt0.1" in why
    runs[diag.TODAY_TEACHER] = variant(diag.TODAY_TEACHER, 0.1001, 11, spread=0.02)  # ties, and within noise: it stays
    assert diag.winner(runs, list(diag.TEACHERS), diag.TODAY_TEACHER)[0] == diag.TODAY_TEACHER
    runs["t-ema-dt0.01"] = variant("t-ema-dt0.01", 0.1, 11)[:5] + [diag.Run("t-ema-dt0.01", "c", 1)]
    assert diag.winner(runs, list(diag.TEACHERS), diag.TODAY_TEACHER)[0] == "pending"


def _cfg():
    from train.study_plan import load_study

    return load_study(Path(REPO) / "studies" / "stamp-diagnosis.toml")


def _finished(**changes) -> dict:
    """Every variant of the diagnosis finished with the same numbers, then `changes`."""
    runs = {v: variant(v, 0.2, 10) for v in _cfg().policies}
    runs.update(changes)
    return runs


def _comparison(runs: dict, tmp_path: Path):
    from train.study_plan import load_study

    path = tmp_path / "stamp-comparison.toml"
    path.write_text(diag.comparison_study(runs, _cfg()))
    return load_study(path)


def _train_configs(cfg) -> dict:
    """Each variant's PolicyConfig as its first train stage would build it, and that stage's options."""
    from train.run import policy_config
    from train.study_plan import parse_argv, plan_stages

    out = {}
    for s in plan_stages(cfg, "cpu"):
        if s.kind == "train":
            args = parse_argv("train", list(s.argv), s.id)
            variant = Path(s.argv[s.argv.index("--out") + 1]).parent.name  # runs/<suite>/<task>/<variant>/seed<k>
            out.setdefault(variant, (policy_config(args), args))
    return out


@pytest.mark.parametrize("missing, why", [("t-ema-dt0.01", "runs that rules 2-4 read are missing"),  # rule 2
                                          ("time-none", "runs that rules 2-4 read are missing"),  # rule 3
                                          ("r10-prior", "runs that rules 2-4 read are missing"),  # rule 4
                                          ("r00-flowpolicy", r"rule 0 \(r01 = r00\) is still pending")])
def test_no_comparison_study_while_a_rule_that_sets_a_default_is_pending(missing, why):
    runs = _finished()
    runs[missing][3].successes = None
    with pytest.raises(diag.StampError, match=why):
        diag.comparison_study(runs, _cfg())


def test_no_comparison_study_from_a_void_diagnosis_and_pending_ladder_rungs_do_not_hold_it_back():
    runs = _finished(**{"r01-stamp-path": variant("r01-stamp-path", 0.21, 10)})
    with pytest.raises(diag.StampError, match="chooses nothing: void: r01 does not reproduce r00"):
        diag.comparison_study(runs, _cfg())
    runs = _finished()
    runs["r05-history"][0].successes = None  # rule 1 only: it changes no default
    assert "[train.stamp]" in diag.comparison_study(runs, _cfg())


def test_a_train_sub_table_the_protocol_does_not_carry_is_refused():
    import dataclasses

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train={**cfg.train, "metaworld": {"n-act": 2}})
    with pytest.raises(diag.StampError, match=r"train sub-tables \['metaworld'\]"):
        diag.comparison_study(_finished(), cfg)


def test_toml_keys_and_values_round_trip():
    import tomllib

    text = "\n".join(diag._toml_table(("variants", "t-ema-dt0.1"), {"policy": "stamp", "note": 'a "q" \x7f Δt', "lr": 2e-3,
                                                                    "set": ["x=1", 2, 0.5, True], "sub": {"k": 1}}))
    assert tomllib.loads(text) == {"variants": {"t-ema-dt0.1": {"policy": "stamp", "note": 'a "q" \x7f Δt', "lr": 0.002,
                                                               "set": ["x=1", 2, 0.5, True], "sub": {"k": 1}}}}
    for bad in (None, {"a": 1}, [None]):
        with pytest.raises(TypeError, match="a study file holds no"):
            diag._toml(bad)


def test_the_comparison_study_carries_the_rules_choice_and_the_declared_protocol(tmp_path):
    runs = _finished(**{"t-online-dt0.1": variant("t-online-dt0.1", 0.1, 14)})  # the teacher and the time winner
    cfg, diagnosis = _comparison(runs, tmp_path), _cfg()
    assert [t for _, t in cfg.tasks] == ["button-press-wall", "dial-turn", "door-close", "coffee-pull"]
    assert cfg.policies == ["stamp", "flowpolicy", "dp3", "flowpolicy-equal"]  # STAMP's own Δt is 0.1: no stamp-equal
    assert (cfg.seeds, cfg.retries, cfg.collect, cfg.eval) == (diagnosis.seeds, diagnosis.retries, diagnosis.collect, diagnosis.eval)
    # the file names each setting, also where it equals today's default: a later change of default must not change the study
    plain = {k: v for k, v in diagnosis.train.items() if not isinstance(v, dict) and k != "cfm-delta-t"}
    assert {k: v for k, v in cfg.train.items() if not isinstance(v, dict)} == plain and plain["stretch"] == 4
    assert cfg.train["stamp"] == {"history": 7, "teacher": "online", "teacher-decay": 0.95, "cfm-delta-t": 0.1,
                                  "time-index": "absolute", "inpaint-prob": 0.25}
    assert (cfg.train["flowpolicy"], cfg.train["dp3"]) == ({"cfm-delta-t": 0.01}, {"inference-steps": 10})
    assert cfg.variants == {"flowpolicy-equal": {"policy": "flowpolicy", "cfm-delta-t": 0.1}}
    built = _train_configs(cfg)
    stamp, args = built["stamp"]
    assert (stamp.teacher, stamp.cfm_delta_t, stamp.time_index, stamp.inpaint_prob) == ("online", 0.1, "absolute", 0.25)
    assert built["flowpolicy"][0].cfm_delta_t == 0.01 and built["flowpolicy-equal"][0].cfm_delta_t == 0.1
    assert (built["dp3"][0].generator, built["dp3"][0].inference_steps) == ("ddim", 10)
    diagnosis = _train_configs(_cfg())["r11-inpaint"][1]
    for name in ("preset", "epochs", "batch_size", "stretch", "lr", "warmup_steps", "eval_every", "n_act", "history"):
        assert getattr(args, name) == getattr(diagnosis, name), name  # the diagnosis's budget
    assert comp_row_variants(cfg)["STAMP"] == "stamp"


def test_a_chosen_delta_t_of_0_01_adds_stamps_equal_row_and_a_drop_at_r11_turns_inpainting_off(tmp_path):
    runs = _finished(**{"t-stopgrad-dt0.01": variant("t-stopgrad-dt0.01", 0.1, 14),
                        "time-window": variant("time-window", 0.1, 14),
                        "r11-inpaint": variant("r11-inpaint", 0.2, 2)})  # 10/20 at r10 -> 2/20
    cfg = _comparison(runs, tmp_path)
    assert cfg.policies[-1] == "stamp-equal" and cfg.variants["stamp-equal"] == {"policy": "stamp", "cfm-delta-t": 0.1}
    assert (cfg.train["stamp"]["teacher"], cfg.train["stamp"]["cfm-delta-t"], cfg.train["stamp"]["inpaint-prob"]) == ("stopgrad", 0.01, 0.0)
    built = _train_configs(cfg)
    stamp = built["stamp"][0]
    assert (stamp.teacher, stamp.cfm_delta_t, stamp.time_index, stamp.inpaint_prob) == ("stopgrad", 0.01, "window", 0.0)
    equal = built["stamp-equal"][0]
    assert (equal.teacher, equal.cfm_delta_t, equal.time_index, equal.inpaint_prob) == ("stopgrad", 0.1, "window", 0.0)
    assert comp_row_variants(cfg)["STAMP"] == "stamp-equal"
    assert "teacher and Δt of t-stopgrad-dt0.01, time index of time-window, inpainting: r11 against r10 drops (success)" in (
        tmp_path / "stamp-comparison.toml").read_text()


def comp_row_variants(cfg) -> dict:
    spec = importlib.util.spec_from_file_location("stamp_comparison", Path(REPO) / "scripts" / "stamp_comparison.py")
    comp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(comp)
    return comp.row_variants(comp.EQUAL, cfg)


@pytest.mark.slow
def test_the_script_reads_a_study_folder_and_writes_between_the_markers(tmp_path):
    cfg = _cfg()
    (tmp_path / "study.toml").write_text(cfg.source)
    for task in ("plate-slide", "button-press"):
        for v in ("r00-flowpolicy", "r01-stamp-path"):
            for seed in cfg.seeds:
                run = tmp_path / "runs" / "metaworld" / task / v / f"seed{seed}"
                run.mkdir(parents=True)
                (run / "results.json").write_text(json.dumps({"held_out": [{"step": 58, "epoch": 2, "val_action_mse": 0.5},
                                                                            {"step": 290, "epoch": 10, "val_action_mse": 0.14}]}))
                (run / "eval.json").write_text(json.dumps({"complete": True, "successes": 7, "episodes": 20, "seed": seed,
                                                       "checkpoint": str(run.relative_to(tmp_path) / "latest.pt")}))
    doc = tmp_path / "doc.md"
    doc.write_text(f"head\n{diag.START}\nold\n{diag.END}\ntail\n")
    r = subprocess.run([sys.executable, "scripts/stamp_diagnosis.py", str(tmp_path), "--markdown", str(doc),
                        "--figures", str(tmp_path / "fig")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    text = doc.read_text()
    assert text.startswith("head\n") and text.endswith("tail\n") and "old" not in text
    assert "**Shared code (r01 = r00):** pending" in text  # drawer-close has not run
    assert "| r00-flowpolicy | 0.1400 ± 0.0000 | 28/80 (35 %) | 14/40 · 14/40 · – | 4 of 6 |" in text
    assert "**Rule's choice:** pending" in text
    assert (tmp_path / "fig" / "ladder.png").stat().st_size > 1000
    study = tmp_path / "comparison.toml"
    r = subprocess.run([sys.executable, "scripts/stamp_diagnosis.py", str(tmp_path), "--comparison-study", str(study)],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "the diagnosis has not chosen" in r.stderr and not study.exists()
    (tmp_path / "empty").mkdir()
    r = subprocess.run([sys.executable, "scripts/stamp_diagnosis.py", str(tmp_path / "empty")], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "holds no study.toml" in r.stderr


def _study_folder(tmp_path: Path, finished: bool = False) -> Path:
    """A diagnosis study folder: every run finished with the same numbers (the rule then chooses), or plate-slide's
    r00 and r01 only."""
    cfg = _cfg()
    out = tmp_path / "study"
    out.mkdir()
    (out / "study.toml").write_text(cfg.source)
    for task in [t for _, t in cfg.tasks] if finished else ["plate-slide"]:
        for v in cfg.policies if finished else ["r00-flowpolicy", "r01-stamp-path"]:
            for seed in cfg.seeds:
                run = out / "runs" / "metaworld" / task / v / f"seed{seed}"
                run.mkdir(parents=True)
                (run / "results.json").write_text(json.dumps({"held_out": [{"step": 290, "epoch": 10, "val_action_mse": 0.2}]}))
                (run / "eval.json").write_text(json.dumps({"complete": True, "successes": 7, "episodes": 20, "seed": seed,
                                                       "checkpoint": str(run.relative_to(out) / "latest.pt")}))
    return out


def _doc(tmp_path: Path, text: str | None = None) -> Path:
    doc = tmp_path / "doc.md"
    doc.write_text(f"head\n{diag.START}\nold\n{diag.END}\ntail\n" if text is None else text)
    return doc


def test_a_refused_report_writes_nothing(tmp_path):
    """Every output is made and checked before the first is written: no figure from a report refused afterwards."""
    fig, new, doc = tmp_path / "fig", tmp_path / "cmp.toml", _doc(tmp_path)
    with pytest.raises(diag.StampError, match="the diagnosis has not chosen"):
        diag.main([str(_study_folder(tmp_path)), "--figures", str(fig), "--markdown", str(doc), "--comparison-study", str(new)])
    assert not fig.exists() and not new.exists() and "old" in doc.read_text()


def test_a_doc_without_its_markers_or_a_folder_in_a_figures_place_refuses_every_output(tmp_path):
    out, fig, new = _study_folder(tmp_path, finished=True), tmp_path / "fig", tmp_path / "cmp.toml"
    swapped = _doc(tmp_path, f"head\n{diag.END}\nold\n{diag.START}\n")  # an IndexError before
    with pytest.raises(diag.StampError, match=r"lacks the markers .* \(the start marker, then the end one\)"):
        diag.main([str(out), "--figures", str(fig), "--markdown", str(swapped), "--comparison-study", str(new)])
    assert not fig.exists() and not new.exists()
    (fig / "teacher.png").mkdir(parents=True)
    doc = _doc(tmp_path)
    with pytest.raises(diag.StampError, match="teacher.png is a folder, so the figure cannot be written there"):
        diag.main([str(out), "--figures", str(fig), "--markdown", str(doc), "--comparison-study", str(new)])
    assert not (fig / "ladder.png").exists() and not new.exists() and "old" in doc.read_text()


def test_the_report_writes_every_output_and_a_read_only_doc_stays_read_only(tmp_path):
    out, fig, new, doc = _study_folder(tmp_path, finished=True), tmp_path / "fig", tmp_path / "cmp.toml", _doc(tmp_path)
    doc.chmod(0o444)  # came back 644 before
    assert diag.main([str(out), "--figures", str(fig), "--markdown", str(doc), "--comparison-study", str(new)]) == 0
    assert doc.stat().st_mode & 0o777 == 0o444 and "old" not in doc.read_text() and doc.read_text().endswith("tail\n")
    assert (fig / "ladder.png").stat().st_size > 1000 and (fig / "teacher.png").stat().st_size > 1000
    assert 'name = "stamp-comparison"' in new.read_text()


def test_a_doc_that_is_not_utf8_text_is_refused(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_bytes(f"{diag.START}\n\xff\n{diag.END}\n".encode("latin-1"))  # a UnicodeDecodeError before
    with pytest.raises(diag.StampError, match="doc.md is not UTF-8 text"):
        diag.main([str(_study_folder(tmp_path)), "--markdown", str(doc)])


@pytest.mark.parametrize("option, path, why", [
    ("--markdown", "missing.md", "missing.md does not exist"),  # FileNotFoundError before
    ("--markdown", "folder", "folder is a folder; a file is expected"),  # IsADirectoryError before
    ("--comparison-study", "afile/cmp.toml", "afile is a file, so .*cmp.toml cannot be created under it"),
    ("--comparison-study", "folder", "folder is a folder; a file path is expected"),
    ("--comparison-study", "afile", "afile exists and was left as it is: remove it first"),
    ("--figures", "afile", "afile is a file; a folder is expected"),  # FileExistsError before
    ("--figures", "afile/fig", "afile is a file, so .*fig cannot be created under it"),
])
def test_output_paths_that_cannot_work_are_refused_while_parsing(tmp_path, capsys, option, path, why):
    import re

    out = _study_folder(tmp_path)
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("kept\n")
    with pytest.raises(SystemExit) as e:
        diag.main([str(out), option, str(tmp_path / path)])
    assert e.value.code == 2 and re.search(why, capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "folder", "study"] and not any((tmp_path / "folder").iterdir())
    assert (tmp_path / "afile").read_text() == "kept\n"


def test_a_folder_of_another_study_is_refused(tmp_path):
    out = _study_folder(tmp_path)
    (out / "study.toml").write_text((Path(REPO) / "studies" / "cpu-smoke.toml").read_text())  # every verdict "pending" before
    with pytest.raises(diag.StampError, match="holds the study 'cpu-smoke', but this script reads the study 'stamp-diagnosis'"):
        diag.main([str(out)])


def test_a_broken_record_is_an_error_naming_it(tmp_path):
    out = _study_folder(tmp_path)
    bad = out / "runs" / "metaworld" / "plate-slide" / "r01-stamp-path" / "seed1" / "eval.json"
    bad.write_text('{"complete": true, "successes": 30, "episodes": 20}')  # counted before
    with pytest.raises(diag.StampError, match=f"^{bad}: successes is 30, not a whole number from 0 to its 20 episodes; "
                                              "remove it and rerun its eval stage"):
        diag.main([str(out)])
