"""KEY=VALUE command-line overrides (endojax.overrides)."""

import dataclasses

import pytest

from endojax.overrides import field_names, parse_override, parse_overrides, parse_value


@dataclasses.dataclass(frozen=True)
class _Cfg:
    horizon: int = 20
    name: str = "tip"
    sizes: tuple = (8, 8)


def test_values_are_literals_else_strings():
    assert parse_value("5") == 5 and parse_value("0.1") == 0.1 and parse_value("(8, 8)") == (8, 8)
    assert parse_value("True") is True and parse_value("None") is None
    assert parse_value("lumen") == "lumen" and parse_value("'5'") == "5"
    assert parse_value("a=b") == "a=b"


def test_keys_are_checked_against_the_fields():
    fields = field_names(_Cfg)
    assert fields == {"horizon", "name", "sizes"}
    assert parse_override("horizon=5", fields) == ("horizon", 5)
    assert parse_override("name=x=y", fields) == ("name", "x=y")  # (the first "=" splits)
    assert parse_overrides(["horizon=5", "horizon=6", "sizes=(1,)"], fields) == {"horizon": 6, "sizes": (1,)}
    with pytest.raises(ValueError, match=r"--nmpc: unknown NMPCConfig field 'horizn'; known: horizon, name, sizes"):
        parse_override("horizn=5", fields, flag="--nmpc", what="NMPCConfig")
    with pytest.raises(ValueError, match="--set expects KEY=VALUE"):
        parse_override("horizon", fields)
    with pytest.raises(ValueError, match="expects KEY=VALUE"):
        parse_override("=5")
    assert parse_override("anything=1") == ("anything", 1)  # (no fields: any key)


def test_train_cli_env_overrides_name_the_field():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "train.py"
    spec = importlib.util.spec_from_file_location("endojax_train_cli_overrides", path)
    cli = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = cli
    spec.loader.exec_module(cli)
    assert cli.parse_env_override("n_body=6") == ("n_body", 6)  # a GuidewireConfig field
    assert cli.parse_env_override("targets=('lcca',)") == ("targets", ("lcca",))  # a NavigationConfig field
    assert cli.parse_env_override("sdf=grid") == ("sdf", "grid")
    with pytest.raises(SystemExit, match="unknown NavigationConfig / GuidewireConfig field 'n_bodies'"):
        cli.parse_env_override("n_bodies=6")
