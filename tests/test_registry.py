"""Registries of drivers, loading paths and analysers, filled through entry points."""

from importlib import metadata

import pytest

from granular import InputError, analysis, drivers, loading
from granular.io.eventlog import EventLog
from granular.loading.biaxial import Biaxial, Isotropic
from granular.registry import Registry


def _fake_entry_points(group, *values):
    eps = [metadata.EntryPoint(name, value, group) for name, value in values]

    def entry_points(*, group=None, **kw):
        return [ep for ep in eps if ep.group == group]

    return entry_points


def test_builtins_are_declared_as_entry_points():
    """The built-ins are found like third-party plugins: through the installed metadata.

    Only the entry points of the ``granular`` distribution itself are compared; the
    plugin packages of ``plugins/`` add their own to the same groups.
    """
    ours = metadata.distribution("granular").entry_points
    names = {g: {ep.name: ep.value for ep in ours if ep.group == g}
             for g in ("granular.drivers", "granular.loading", "granular.analysers")}
    assert names["granular.drivers"]["gqsm"] == "granular.drivers.gqsm:GQSMDriver"
    assert names["granular.loading"] == {"biaxial": "granular.loading.biaxial:Biaxial",
                                         "isotropic": "granular.loading.biaxial:Isotropic"}
    assert names["granular.analysers"] == {
        "eventlog": "granular.io.eventlog:EventLog",
        "increments": "granular.analysis.increments:Increments",
        "fixed_increments": "granular.analysis.fixed:FixedIncrements"}


def test_builtins_resolve_through_the_registries():
    assert loading.get("biaxial") is Biaxial and loading.get("isotropic") is Isotropic
    assert {"biaxial", "isotropic"} <= set(loading.available())
    assert analysis.get("eventlog") is EventLog
    assert "eventlog" in analysis.available()


def test_toy_driver_is_registered_for_the_test_only(toy):
    assert "toy" in drivers.available() and drivers.get("toy") is toy.ToyDriver
    toy.unregister()
    assert "toy" not in drivers.available()
    toy.register()


def test_get_accepts_a_class():
    class Mine(Biaxial):
        name = "mine"

    assert loading.get(Mine) is Mine
    assert "mine" not in loading.available()


def test_unknown_name_lists_what_is_available():
    with pytest.raises(InputError, match=r"unknown loading path 'nope'; available: biaxial, "
                                         r"isotropic"):
        loading.get("nope")
    with pytest.raises(ValueError):  # InputError is a ValueError too
        analysis.get("nope")


def test_broken_plugin_is_a_warning_not_a_crash(monkeypatch):
    group = "granular.test_plugins"
    monkeypatch.setattr(metadata, "entry_points", _fake_entry_points(
        group, ("good", "granular.loading.biaxial:Biaxial"),
        ("missing", "granular.no_such_module:Thing"),
        ("typo", "granular.loading.biaxial:NoSuchClass")))
    reg = Registry(group, "widget")
    with pytest.warns(RuntimeWarning) as caught:
        names = reg.available()
    assert names == ["good"]
    messages = " ".join(str(w.message) for w in caught)
    assert "'missing'" in messages and "'typo'" in messages
    assert reg.get("good") is Biaxial
    with pytest.raises(InputError, match="available: good"):
        reg.get("missing")


def test_broken_driver_plugin_keeps_the_others(monkeypatch, toy):
    """A third party's broken driver in the real registry: a warning, the rest works."""
    saved = (dict(drivers.registry._entries), drivers.registry._discovered)
    monkeypatch.setattr(metadata, "entry_points", _fake_entry_points(
        "granular.drivers", ("broken", "granular.no_such_module:Driver")))
    drivers.registry._entries = {}
    drivers.registry._discovered = False
    try:
        with pytest.warns(RuntimeWarning, match="driver plugin 'broken'"):
            toy.register()
        assert drivers.get("toy") is toy.ToyDriver
        assert "broken" not in drivers.available()
    finally:
        drivers.registry._entries, drivers.registry._discovered = saved


def test_discovery_is_cached(monkeypatch):
    calls = []
    fake = _fake_entry_points("granular.test_cache",
                              ("biaxial", "granular.loading.biaxial:Biaxial"))

    def counting(**kw):
        calls.append(kw)
        return fake(**kw)

    monkeypatch.setattr(metadata, "entry_points", counting)
    reg = Registry("granular.test_cache", "widget")
    for _ in range(3):
        reg.available()
        reg.get("biaxial")
    assert len(calls) == 1


def test_register_and_replace():
    reg = Registry("granular.test_none", "widget")
    reg.register("a", Biaxial)
    reg.register("a", Biaxial)  # the same class again is fine
    with pytest.raises(InputError, match="already registered"):
        reg.register("a", Isotropic)
    reg.register("a", Isotropic, replace=True)
    assert reg.get("a") is Isotropic and "a" in reg and list(reg) == ["a"]
    reg.unregister("a")
    reg.unregister("a")
    assert reg.available() == []
