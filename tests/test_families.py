import pytest
from gymnasium.utils.env_checker import check_env

from ghp_pyro.envs.families import FAMILIES, TaskError, get_family


@pytest.mark.parametrize("name", list(FAMILIES))
def test_splits_cover_are_disjoint_and_reproducible(name):
    family = get_family(name)
    splits = family.splits(0)
    train, weak, holdout, wide = (set(splits[k]) for k in ("train", "weak", "holdout", "wide"))
    assert len(train) == family.num_train
    for f in family.factors:
        assert {t[f.name] for t in train} == set(f.seen_values), f.name
        assert not any(t[f.name] in f.holdout for t in train | weak | wide)
    assert not (train & weak) and not (train & holdout) and not (weak & holdout)
    assert not (wide & weak) and not (wide & holdout)
    assert len(weak) == family.num_weak
    assert holdout and all(any(t[f.name] in f.holdout for f in family.factors) for t in holdout)
    # weak tasks combine seen values only
    for t in weak:
        assert all(t[f.name] in f.seen_values for f in family.factors)
    assert family.splits(0) == splits
    assert len(wide) > len(train)
    # validation: never a trained or tested task, and every task a value it is scored on
    validation = set(splits["validation"])
    assert validation and not (validation & (train | weak | holdout))
    assert not any(t[f.name] in f.holdout for t in validation for f in family.factors)


def test_the_validation_split_changed_no_other_split():
    """The cartpole's splits as they were drawn before the validation split existed."""
    family = get_family("cartpole-swingup")
    weak = ["0.5,1.0,1.0", "0.5,1.2,0.0", "0.5,1.2,1.0", "0.7,1.2,-1.0", "0.9,1.2,-1.0"]
    holdout = ["0.7,1.0,0.5", "0.9,1.0,0.5", "0.9,1.2,0.5"]
    for split, values in (("weak", weak), ("holdout", holdout)):
        assert [",".join(str(v) for _, v in t.items) for t in family.split(split)] == values
    assert len(family.split("train")) == 10 and str(family.split("train")[-1]) == (
        "pole_length=0.9,action_scale=1.2,goal_x=1.0")
    validation = family.split("validation")
    assert sum(t["goal_x"] == -0.5 for t in validation) == 3  # unseen goal, as holdout's 0.5
    assert len(validation) == 8


def test_split_seed_changes_splits_but_not_holdout_value():
    family = get_family("crippled-leg-direction-ant")
    a, b = family.splits(0), family.splits(1)
    assert a["train"] != b["train"]
    assert {t["direction"] for t in a["holdout"]} == {t["direction"] for t in b["holdout"]}


def test_crippled_leg_holdout_has_every_leg():
    family = get_family("crippled-leg-direction-ant")
    holdout = family.splits()["holdout"]
    assert sorted(t["leg"] for t in holdout) == [0, 1, 2, 3]
    assert len(family.splits()["train"]) == 12


@pytest.mark.parametrize("name", list(FAMILIES))
def test_task_strings_round_trip(name):
    family = get_family(name)
    for tasks in family.splits().values():
        for t in tasks:
            assert family.parse_task(str(t)) == t


def test_bad_task_strings_name_valid_choices():
    family = get_family("crippled-leg-direction-ant")
    with pytest.raises(TaskError, match="valid: 0, 1, 2, 3"):
        family.parse_task("leg=7,direction=N")
    with pytest.raises(TaskError, match="valid: leg, direction"):
        family.parse_task("arm=1,direction=N")
    with pytest.raises(TaskError, match="misses"):
        family.parse_task("leg=1")
    with pytest.raises(TaskError, match="leg is given twice"):
        family.parse_task("leg=1,leg=2,direction=N")
    with pytest.raises(TaskError, match="cartpole-swingup"):
        get_family("hopper")
    # one factor: no unseen combinations
    with pytest.raises(TaskError, match="direction-ant has no weak tasks; valid: train, holdout"):
        get_family("direction-ant").resolve_tasks("weak")


@pytest.mark.parametrize("name", list(FAMILIES))
def test_env_checker_on_several_tasks(name):
    family = get_family(name)
    for task in family.splits()["train"][:2] + family.splits()["holdout"][:1]:
        env = family.make_env(task)
        check_env(env.unwrapped, skip_render_check=True)
        env.close()


def test_wide_direction_tasks_make_envs_with_angles():
    family = get_family("direction-ant")
    wide_only = [t for t in family.splits()["wide"] if t not in family.splits()["train"]]
    env = family.make_env(wide_only[0])
    env.reset(seed=0)
    assert isinstance(env.unwrapped.task["direction"], float)
    env.close()
