import pytest

from cbrlhf_core.config import ConfigError, apply_overrides, from_dict, preset, to_dict


def test_overrides_reach_nested_fields_with_types():
    cfg = apply_overrides(preset("test"), ["sac.lr=3e-4", "feedback.teacher.mistake=0.1",
                                           "sac.hidden=64,64", "algorithm=parl",
                                           "cost.threshold=none", "sac.learn_temperature=false"])
    assert cfg.sac.lr == 3e-4 and cfg.feedback.teacher.mistake == 0.1
    assert cfg.sac.hidden == (64, 64) and cfg.algorithm == "parl"
    assert cfg.cost.threshold is None and cfg.sac.learn_temperature is False


def test_round_trip():
    cfg = preset("demo")
    assert to_dict(from_dict(to_dict(cfg))) == to_dict(cfg)


@pytest.mark.parametrize("override,message", [
    ("sac.lr", "key=value"), ("sac.batch_size=1.5", "expects int"),
    ("upper.nothing=1", "unknown setting"), ("sac=3", "is a section"),
])
def test_bad_overrides(override, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(preset("test"), [override])


def test_validation_messages():
    cfg = preset("test")
    cfg.steps_per_iter = cfg.total_steps + 1
    with pytest.raises(ConfigError, match="no complete outer iteration"):
        cfg.validate()
    cfg = preset("test")
    cfg.upper.score_estimator = "magic"
    with pytest.raises(ConfigError, match="score_estimator"):
        cfg.validate()
    for name, value in (("successor_head", "nxt"), ("rollout_count", 0)):
        cfg = preset("test")
        setattr(cfg.upper, name, value)
        with pytest.raises(ConfigError, match=f"upper.{name}"):
            cfg.validate()


def test_every_preset_validates_and_medium_learns_past_the_demo():
    from cbrlhf_core.config import PRESETS

    for name in PRESETS:
        preset(name).validate()
    medium, paper = preset("medium"), preset("paper")
    assert medium.total_steps >= 50_000 and medium.sac.target_update_every == 1
    assert medium.iterations * medium.feedback.pairs_per_iter >= 500  # B-Pref's low end
    assert paper.sac.target_update_every == 10  # appendix A.10, kept in the paper preset


@pytest.mark.parametrize("override", ["lagrange.estimator=median", "lagrange.window_steps=0",
                                      "upper.indirect_ratio_max=0"])
def test_bad_dual_and_hypergradient_settings_are_refused(override):
    with pytest.raises(ConfigError):
        apply_overrides(preset("test"), [override]).validate()


@pytest.mark.parametrize("override, message", [("cost.kind=foo", "unknown cost kind"),
                                               ("cost.quantity=bar", "quantity"),
                                               ("cost.threshold=-1", "threshold")])
def test_a_bad_cost_is_refused_by_validate_with_its_reason(override, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(preset("test"), [override]).validate()


def test_a_configuration_saved_before_the_renames_still_loads():
    old = to_dict(preset("test"))
    old["algo"] = old.pop("algorithm")
    old["upper"]["steps_per_iter"] = old["upper"].pop("updates_per_iter")
    cfg = from_dict(old)
    assert cfg.algorithm == "cb-rlhf" and cfg.upper.updates_per_iter == preset("test").upper.updates_per_iter
