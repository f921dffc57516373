"""The env option checks (`envs.options`): each kind of bad input gets its message; good ones are parsed."""

import math

import numpy as np
import pytest

import envs
from envs.core import MultiAgentEnv
from envs.options import (
    ANY_REAL,
    BOOLEAN,
    COMMON_RULES,
    INTERVAL,
    POSITIVE,
    Choice,
    Integer,
    Real,
    check_options,
)

RULES = {
    "reward": Choice(("dense", "sparse")),
    "episode_length": Integer(1),
    "caps": Integer(0),
    "radius": POSITIVE,
    "ratio": Real(0.0, 1.0),
    "reach": Real(0.0, 0.21, low_open=True),
    "weight": ANY_REAL,
    "flag": BOOLEAN,
    "band": INTERVAL,
}
GOOD = dict(
    reward="sparse",
    episode_length=25,
    caps=0,
    radius=0.1,
    ratio=1,
    reach=0.21,
    weight=-3,
    flag=True,
    band=(0, 1),
)


@pytest.mark.parametrize(
    "option,value,message",
    [
        ("reward", "shaped", "reward='shaped' must be one of: dense, sparse"),
        ("reward", True, "reward=True must be one of: dense, sparse"),
        ("reward", ["dense"], r"reward=\['dense'\] must be one of: dense, sparse"),
        ("episode_length", 0, "episode_length=0 must be an integer >= 1"),  # below the bound
        ("episode_length", 2.5, "episode_length=2.5 must be an integer >= 1"),  # not an integer
        ("episode_length", 25.0, "episode_length=25.0 must be an integer >= 1"),  # a float, even a whole one
        ("episode_length", True, "episode_length=True must be an integer >= 1"),  # a bool is no count
        ("caps", None, "caps=None must be an integer >= 0"),
        ("caps", -1, "caps=-1 must be an integer >= 0"),
        ("radius", 0.0, r"radius=0.0 must be a number in \(0.0, inf\]"),  # the open end
        ("radius", float("nan"), r"radius=nan must be a number in \(0.0, inf\]"),
        ("radius", "0.1", r"radius='0.1' must be a number in \(0.0, inf\]"),
        ("ratio", 1.5, r"ratio=1.5 must be a number in \[0.0, 1.0\]"),  # above the closed end
        ("ratio", -0.1, r"ratio=-0.1 must be a number in \[0.0, 1.0\]"),
        ("ratio", False, r"ratio=False must be a number in \[0.0, 1.0\]"),
        ("reach", 0.5, r"reach=0.5 must be a number in \(0.0, 0.21\]"),
        ("weight", None, r"weight=None must be a number in \[-inf, inf\]"),
        ("flag", "yes", "flag='yes' must be True or False"),
        ("flag", 1, "flag=1 must be True or False"),
        ("band", (1.0, 0.5), r"band=\(1.0, 0.5\) must be a pair \(low, high\) of numbers with low < high"),
        ("band", (1.0, 1.0), r"band=\(1.0, 1.0\) must be a pair"),  # an empty interval
        ("band", (0.0, 1.0, 2.0), r"band=\(0.0, 1.0, 2.0\) must be a pair"),
        ("band", 0.5, "band=0.5 must be a pair"),
        ("band", "ab", "band='ab' must be a pair"),
        ("band", (0.0, "1"), r"band=\(0.0, '1'\) must be a pair"),
        ("band", (float("nan"), 1.0), r"band=\(nan, 1.0\) must be a pair"),
    ],
)
def test_each_kind_of_bad_value_names_the_env_option_value_and_what_is_allowed(option, value, message):
    with pytest.raises(ValueError, match=f"^toy: {message}"):
        check_options("toy", RULES, GOOD | {option: value})


def test_good_values_are_parsed_to_plain_python_types():
    values = GOOD | dict(
        episode_length=np.int64(7), ratio=1, weight=-math.inf, flag=np.bool_(False), band=[0, 1]
    )
    parsed = check_options("toy", RULES, values)
    assert list(parsed) == list(values)  # the constructor's order
    assert parsed["episode_length"] == 7 and type(parsed["episode_length"]) is int
    assert parsed["ratio"] == 1.0 and type(parsed["ratio"]) is float
    assert parsed["weight"] == -math.inf  # an infinite end is allowed where the range includes it
    assert parsed["flag"] is False
    assert parsed["band"] == (0.0, 1.0) and all(type(x) is float for x in parsed["band"])
    assert check_options("toy", RULES, GOOD | {"band": (0.7, math.inf)})["band"] == (0.7, math.inf)


def test_every_option_needs_a_rule_and_every_rule_an_option():
    # `self` and a `__class__` cell (from a constructor that calls super()) are not options
    check_options("toy", RULES, GOOD | {"self": object(), "__class__": object})
    with pytest.raises(TypeError, match=r"options without a rule: \['colour'\]"):
        check_options("toy", RULES, GOOD | {"colour": "red"})
    with pytest.raises(TypeError, match=r"rules without an option: \['band'\]"):
        check_options("toy", RULES, {k: v for k, v in GOOD.items() if k != "band"})


class OptionsEnv(MultiAgentEnv):
    name = "options_env"

    def __init__(self, *, reward="dense", episode_length=10, cover_radius=0.5):
        self.set_options({**COMMON_RULES, "cover_radius": POSITIVE}, locals())


def test_set_options_keeps_parsed_values_as_attributes_and_reward_as_reward_type():
    env = OptionsEnv(reward="sparse", episode_length=np.int32(3))
    assert (env.reward_type, env.episode_length, env.cover_radius) == ("sparse", 3, 0.5)
    assert type(env.episode_length) is int
    with pytest.raises(ValueError, match=r"options_env: cover_radius=-1 must be a number in \(0.0, inf\]"):
        OptionsEnv(cover_radius=-1)


@pytest.mark.parametrize("name", ["navigation", "reference"])
def test_registered_envs_check_through_the_helper(name):
    # the MPE envs are cheap to build; the MuJoCo ones are covered by tests/envs/test_mamujoco_env.py
    with pytest.raises(ValueError, match=f"^{name}: reward='shaped' must be one of: dense, sparse$"):
        envs.make(name, reward="shaped")
    with pytest.raises(ValueError, match=f"^{name}: episode_length=0 must be an integer >= 1$"):
        envs.make(name, episode_length=0)
