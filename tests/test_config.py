"""The configuration contract: documented fields, groups with flat names, presets as data."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.algorithms import ALGORITHMS, get_algorithm, setting_names
from rcnmp_opt.core.config import BaseConfig, config
from rcnmp_opt.rcnmp.config import PRESETS, MutationSettings


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_every_setting_has_a_one_line_doc_that_help_shows(algo: str) -> None:
    cls = get_algorithm(algo).config_class
    docs = cls.setting_docs()
    assert set(docs) == set(setting_names(algo))
    for name, doc in docs.items():
        assert doc, f"{cls.__name__}: setting {name!r} has no documentation"
        assert len(doc) <= 100, f"{cls.__name__}.{name}: a doc of one line, not {len(doc)} chars"
        assert doc in (cls.__doc__ or ""), f"help({cls.__name__}) does not show {name!r}"


def test_flat_names_dotted_paths_and_groups_address_the_same_setting() -> None:
    by_flat = RCNMPConfig(mutation_sigma=0.2, latent_dim=3)
    by_path = RCNMPConfig(**{"mutation.sigma": 0.2, "model.latent_dim": 3})
    by_group = RCNMPConfig(mutation=MutationSettings(sigma=0.2), model={"latent_dim": 3})
    assert by_flat == by_path == by_group
    assert by_flat.mutation.sigma == 0.2 == by_flat.get("mutation_sigma")
    assert RCNMPConfig().replace(mutation=False).mutation.enabled is False  # the ablation switch
    # the nested dict form of config.json and checkpoints round-trips
    assert RCNMPConfig.from_overrides(None, **by_flat.to_dict()) == by_flat
    assert by_flat.flat()["mutation_sigma"] == 0.2 and "sigma" not in by_flat.flat()


def test_unknown_or_invalid_settings_are_refused_by_name() -> None:
    with pytest.raises(TypeError, match=r"no setting 'mutation_sgima'.*mutation_sigma"):
        RCNMPConfig(mutation_sgima=0.2)
    with pytest.raises(TypeError, match=r"MutationSettings has no setting 'x'"):
        RCNMPConfig(mutation={"x": 1})
    with pytest.raises(ValueError, match=r"^mutation_sigma must be a non-negative"):
        RCNMPConfig(mutation_sigma=-1.0)
    with pytest.raises(ValueError, match=r"^latent_sampling must be one of"):
        RCNMPConfig(latent_sampling="wide")
    with pytest.raises(ValueError, match=r"^units must be one of"):
        RCNMPConfig(units="metres")
    with pytest.raises(ValueError, match=r"^mutation_max must be at least mutation_sigma \(0.1\)"):
        RCNMPConfig(mutation_max=0.05)


def test_presets_are_data_and_chosen_explicitly() -> None:
    assert (
        set(RCNMPConfig.presets)
        == set(PRESETS)
        == {
            "bottle",
            "paper",
            "via_points",
            "via_points_paper",
            *(f"{p}-{t}" for p in ("paper", "via_points_paper") for t in ("original", "literal")),
        }
    )
    for name, overrides in PRESETS.items():
        preset = RCNMPConfig.preset(name)
        assert preset == RCNMPConfig(**overrides)  # the preset is its overrides, nothing more
    assert RCNMPConfig.preset("paper", beta=0.5).training.beta == 0.5
    with pytest.raises(ValueError, match=r"no preset 'fast'.*'paper'"):
        RCNMPConfig.preset("fast")
    with pytest.raises(ValueError, match="either config or preset"):
        RCNMPOptimizer(np.zeros((10, 1)), config=RCNMPConfig(), preset="paper")


def test_from_env_uses_the_declared_task_family_never_the_id() -> None:
    via = gym.make("rcnmp/ViaPoints-v0")
    assert RCNMPOptimizer.from_env(via).config == RCNMPConfig.via_points()
    assert RCNMPOptimizer.from_env(via, preset="bottle").config == RCNMPConfig()
    assert RCNMPOptimizer.from_env(via, config=RCNMPConfig.paper()).config == RCNMPConfig.paper()

    class MyViaPointsArm(gym.Env):  # the id's substring must not pick a preset
        action_space = gym.spaces.Box(-1.0, 1.0, shape=(20, 2), dtype=np.float64)
        observation_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

        def reset(self, *, seed=None, options=None):
            return np.zeros(1), {}

    env = MyViaPointsArm()
    env.spec = gym.envs.registration.EnvSpec("MyViaPointsArm-v0", entry_point=None)
    assert RCNMPOptimizer.from_env(env).config == RCNMPConfig()


def test_a_plain_config_documents_itself() -> None:
    @config
    class Tiny(BaseConfig):
        """A tiny config."""

        width: int = 3
        """How wide, in cells."""

    assert "width = 3" in Tiny.__doc__ and "How wide, in cells." in Tiny.__doc__
    assert Tiny.setting_docs()["width"] == "How wide, in cells."
    assert dataclasses.is_dataclass(Tiny) and Tiny().replace(width=4).width == 4
    with pytest.raises(dataclasses.FrozenInstanceError):
        Tiny().width = 5  # type: ignore[misc]


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_a_value_of_the_wrong_type_is_refused_naming_the_setting(algo: str) -> None:
    cls = get_algorithm(algo).config_class
    for name in cls.setting_paths():
        for value in ("abc", [1, "x"]):
            with pytest.raises(ValueError, match=rf"^{name} must be"):
                cls.from_overrides(None, **{name: value})
    with pytest.raises(ValueError, match="population_size must be an integer, got 'abc'"):
        cls.from_overrides(None, population_size="abc")
