"""One rule for every task: how a ``task.variants`` selection becomes variant names."""

from __future__ import annotations

import argparse

import pytest

from vista_rt.evaluation import parse_objects
from vista_rt.tasks.base import TASKS, get_task, resolve_variants


@pytest.mark.parametrize("name", sorted(TASKS))
def test_seen_unseen_all_partition_the_variants(name: str) -> None:
    task = get_task(name)
    names = list(task.variant_names())
    seen = resolve_variants(task, ["seen"])
    unseen = resolve_variants(task, ["unseen"])
    assert sorted(seen + unseen) == sorted(names)
    assert not set(seen) & set(unseen)
    assert resolve_variants(task, ["all"]) == names
    # duplicates collapse, order of request is kept
    assert resolve_variants(task, [names[-1], names[0], names[-1]]) == [names[-1], names[0]]


@pytest.mark.parametrize("name", sorted(TASKS))
def test_an_empty_selection_is_the_tasks_default(name: str) -> None:
    task = get_task(name)
    assert resolve_variants(task, []) == list(task.default_variants())


def test_defaults_are_the_training_sets_except_grasping_which_runs_the_configured_object() -> None:
    assert resolve_variants(get_task("cap-unscrewing"), []) == resolve_variants(get_task("cap-unscrewing"), ["seen"])
    assert resolve_variants(get_task("calligraphy"), []) == resolve_variants(get_task("calligraphy"), ["seen"])
    assert resolve_variants(get_task("grasping"), []) == []


def test_named_groups_expand() -> None:
    cap = get_task("cap-unscrewing")
    assert resolve_variants(cap, ["min-scale"]) == ["cap-2cm"]
    assert resolve_variants(cap, ["max-scale", "min-scale"]) == ["cap-6cm", "cap-2cm"]


def test_an_unknown_name_lists_the_sets_and_groups() -> None:
    sets = "seen, unseen, all, multi-object, min-scale, max-scale"
    with pytest.raises(ValueError, match=rf"no variant 'cap-9cm'; expected {sets}"):
        resolve_variants(get_task("cap-unscrewing"), ["cap-9cm"])


def test_the_cli_selection_keeps_all_as_a_name() -> None:
    assert parse_objects("all") == ("all",)
    assert parse_objects("seen, box-4cm") == ("seen", "box-4cm")
    with pytest.raises(argparse.ArgumentTypeError):
        parse_objects("all,seen")
