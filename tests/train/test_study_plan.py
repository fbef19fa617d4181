"""train/study_plan.py: what a study file may say, checked when it is loaded (and its tasks before Ray starts), so that a
mistake is named by the table and key to fix rather than failing in the report at the study's end, writing outside
the report folder, or running one task twice."""

from pathlib import Path

import pytest

from stamp_ms.errors import StampError
from tests.conftest import REPO
from train.study_plan import chart_file, check_task_names, load_study, plan_stages

SMOKE = (Path(REPO) / "studies" / "cpu-smoke.toml").read_text()
GROUP = '[[groups]]\nname = "MetaWorld Easy"\nsuite = "metaworld"\ntasks = ["button-press"]\n'


def study(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


def with_groups(*groups: tuple[str, list[str]]) -> str:
    """The smoke study with these (name, tasks) MetaWorld groups instead of its one."""
    assert GROUP in SMOKE
    tables = "\n".join(f"[[groups]]\nname = {name!r}\nsuite = \"metaworld\"\ntasks = {tasks!r}\n" for name, tasks in groups)
    return SMOKE.replace(GROUP, tables)


@pytest.mark.parametrize("name", ["../../escaped", "a/b", "a\\b", "", ".hidden", " lead", "tab\there"])
def test_a_group_name_that_is_no_safe_file_name_is_refused(tmp_path, name):
    """Issue P6 of the fifth probe: the chart of ../../escaped was written outside the study, a/b failed in the report."""
    with pytest.raises(StampError, match=r"\[\[groups\]\] names \[.*\] cannot name a chart file"):
        load_study(study(tmp_path, with_groups((name, ["button-press"]))))


@pytest.mark.parametrize("other", ["a_b", "A B", "A b"])
def test_two_groups_whose_charts_share_a_file_are_refused(tmp_path, other):
    with pytest.raises(StampError, match=rf"\[\[groups\]\] 'A b' and '{other}' would both be charted as report/a_b.png"):
        load_study(study(tmp_path, with_groups(("A b", ["button-press"]), (other, ["drawer-close"]))))


@pytest.mark.parametrize("name", ["all", "All", "ALL "])
def test_a_group_named_as_the_reports_row_over_all_groups_is_refused(tmp_path, name):
    """With two groups the report adds a row named "all" (beside the paper's 37-task average): a group of that name
    would be a second row of the same name, with the paper's average beside it."""
    with pytest.raises(StampError, match=rf"\[\[groups\]\] '{name}': the report's row over all groups is called 'all'"):
        load_study(study(tmp_path, with_groups(("Easy", ["button-press"]), (name, ["drawer-close"]))))
    assert load_study(study(tmp_path, with_groups(("all", ["button-press"])))).groups[0].name == "all"  # one group: no such row


def test_a_group_name_with_spaces_names_its_chart(tmp_path):
    cfg = load_study(study(tmp_path, with_groups(("MetaWorld Easy v2.1", ["button-press"]), ("Hard-ish", ["drawer-close"]),
                                                 ("Medium (11), ä", ["reach"]))))
    assert [chart_file(g.name) for g in cfg.groups] == ["metaworld_easy_v2.1.png", "hard-ish.png", "medium_(11),_ä.png"]


@pytest.mark.parametrize("groups, first, second", [
    ((("Easy", ["button-press", "button-press-v3"]),), "'button-press' in [[groups]] 'Easy'", "'button-press-v3' in [[groups]] 'Easy'"),
    ((("Easy", ["button-press"]), ("Again", ["button-press-v3"])), "'button-press' in [[groups]] 'Easy'",
     "'button-press-v3' in [[groups]] 'Again'"),
])
def test_a_task_listed_twice_under_any_spelling_is_refused(tmp_path, groups, first, second):
    """Issue P7: button-press and button-press-v3 were collected, trained and averaged as two tasks."""
    path = study(tmp_path, with_groups(*groups))
    cfg = load_study(path)
    with pytest.raises(StampError) as e:
        check_task_names(cfg, path)
    assert str(e.value) == (f"{path}: the metaworld task button-press-v3 is listed twice, as {first} and as {second}: list "
                            "it once (twice, it would be collected, trained and averaged twice)")
    check_task_names(load_study(study(tmp_path, with_groups(("Easy", ["button-press", "drawer-close-v3"])))), path)


def test_the_same_spelling_twice_is_refused_when_loaded(tmp_path):
    with pytest.raises(StampError, match=r"a task is listed twice \(in one group or in two of the same suite\)"):
        load_study(study(tmp_path, with_groups(("Easy", ["button-press"]), ("Again", ["button-press"]))))


def variant(body: str) -> str:
    """The smoke study with a variant v1 of STAMP listed beside its policies."""
    return (SMOKE.replace('policies = ["stamp", "dp3"]', 'policies = ["stamp", "v1"]')
            + f'\n[variants.v1]\npolicy = "stamp"\n{body}\n')


@pytest.mark.parametrize("text, message", [
    (variant('note = "hello"'), r"Study-file keys to fix: \[variants.v1\] note"),  # [train] note before
    (variant("seed = 3"), r"^\[variants.v1\] sets \['seed'\], which the study sets per stage"),  # [train] sets before
    (SMOKE.replace("history = 3", "histroy = 3"), r"Study-file keys to fix: \[train.stamp\] histroy \(did you mean history\?\)"),
    (SMOKE.replace("history = 3", "seed = 3"), r"^\[train.stamp\] sets \['seed'\]"),
    (SMOKE.replace("batch-size = 16", "bacth-size = 16"), r"Study-file keys to fix: \[train\] bacth-size \(did you mean batch-size\?\)"),
    (SMOKE.replace("quiet = true", "quiet = true\nepisods = 2"), r"Study-file keys to fix: \[eval\] episods"),
])
def test_a_mistake_names_the_table_it_is_in(tmp_path, text, message):
    with pytest.raises(StampError, match=message):
        plan_stages(load_study(study(tmp_path, text)), "cpu")


@pytest.mark.parametrize("text, message", [
    (variant("[variants.v1.metaworld]\nsteps = 3"), r"\[variants.v1\] holds the table\(s\) \[variants.v1.metaworld\]; its "
     r"options are plain values .* put them in \[variants.v1\] itself"),  # "unrecognized arguments: --metaworld {...}" before
    (SMOKE + "\n[train.stamp.x]\nsteps = 3\n", r"\[train.stamp\] holds the table\(s\) \[train.stamp.x\]"),
    ("study = 5\n" + SMOKE.split("[study]")[1], r"study must be a table written \[study\], got 5"),  # a traceback before
    ("variants = 5\n" + SMOKE, r"variants must be a table written \[variants\]"),
])
def test_a_table_where_values_belong_is_refused_when_loaded(tmp_path, text, message):
    with pytest.raises(StampError, match=message):
        load_study(study(tmp_path, text))
