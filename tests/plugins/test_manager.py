"""The plugin manager, through real entry points of throwaway distributions on `sys.path`."""

from __future__ import annotations

import logging

import pytest

from clutterscope.core import MissingDependencyError
from clutterscope.detectors import RXDetector
from clutterscope.plugins import (
    BUILTIN_DISTRIBUTION,
    PluginConflictError,
    PluginError,
    PluginUnavailableError,
    UnknownPluginError,
    load_registry,
)

HEADER = """
from clutterscope.plugins import hookimpl


class Detector:
    name = "{name}"

    def __init__(self, **params):
        self.params = params

    def fit(self, scene):
        return self

    def score(self, scene):
        raise NotImplementedError
"""

# What clutterscope itself registers, through the same hooks as any plugin.
BUILT_IN_DETECTORS = ["kmeans-ae", "rx"]


def detector_plugin(name: str, returns: str = "[Detector]") -> str:
    """Source of a plugin module offering one detector class called `name`."""
    return (
        HEADER.format(name=name)
        + f"""

@hookimpl
def clutterscope_detectors():
    return {returns}
"""
    )


def install_good(site, distribution: str = "acme-good", name: str = "good") -> None:
    module = distribution.replace("-", "_")
    site.install(
        distribution,
        version="1.2.3",
        entry_points={"acme": module},
        modules={module: detector_plugin(name)},
    )


def broken_for(registry, distribution):
    return [b for b in registry.broken if b.distribution == distribution]


# -- the good case ---------------------------------------------------------------------------


def test_good_detector_plugin_is_listed_with_its_distribution_and_version(plugin_site):
    install_good(plugin_site)

    registry = load_registry()

    entry = registry.get("detector", "good")
    assert (entry.distribution, entry.version, entry.plugin) == ("acme-good", "1.2.3", "acme")
    assert entry.cls.__module__ == "acme_good"
    assert registry.detector("good") is entry.cls
    assert entry in registry.entries("detector")
    assert entry.to_dict() == {
        "kind": "detector",
        "name": "good",
        "device": None,
        "distribution": "acme-good",
        "version": "1.2.3",
        "plugin": "acme",
        "class": "acme_good.Detector",
    }
    assert registry.broken == ()


def test_builtins_are_listed_under_the_clutterscope_distribution(plugin_site):
    install_good(plugin_site)

    entry = load_registry().get("detector", "rx")

    assert entry.cls is RXDetector
    assert entry.distribution == BUILTIN_DISTRIBUTION


def test_entry_points_can_be_switched_off_for_hermetic_runs(plugin_site):
    install_good(plugin_site)

    registry = load_registry(entry_points=False)

    assert registry.names("detector") == BUILT_IN_DETECTORS


def test_entry_point_may_name_an_object_inside_a_module(plugin_site):
    source = HEADER.format(name="namespaced") + (
        "\n\nclass Plugin:\n"
        "    @hookimpl\n"
        "    def clutterscope_detectors(self):\n"
        "        return [Detector]\n\n\n"
        "plugin = Plugin()\n"
    )
    plugin_site.install(
        "acme-object", entry_points={"obj": "acme_object:plugin"}, modules={"acme_object": source}
    )

    entry = load_registry().get("detector", "namespaced")

    assert (entry.distribution, entry.plugin) == ("acme-object", "obj")


# -- broken plugins are reported and skipped -------------------------------------------------


@pytest.mark.parametrize(
    ("source", "error"),
    [
        pytest.param(
            "import acme_module_that_does_not_exist\n", "ModuleNotFoundError", id="import"
        ),
        pytest.param("def broken(:\n    pass\n", "SyntaxError", id="syntax"),
        pytest.param("raise RuntimeError('no licence server')\n", "RuntimeError", id="raises"),
    ],
)
def test_plugin_that_fails_to_import_is_reported_and_skipped(plugin_site, source, error):
    plugin_site.install(
        "acme-broken", entry_points={"bad": "acme_broken"}, modules={"acme_broken": source}
    )
    install_good(plugin_site)

    registry = load_registry()

    [broken] = broken_for(registry, "acme-broken")
    assert broken.plugin == "bad"
    assert broken.error.startswith(error)
    assert broken.to_dict() == {
        "distribution": "acme-broken",
        "plugin": "bad",
        "error": broken.error,
    }
    assert registry.names("detector") == sorted(["good", *BUILT_IN_DETECTORS])


def test_entry_point_naming_a_missing_attribute_is_reported_and_skipped(plugin_site):
    plugin_site.install(
        "acme-typo",
        entry_points={"typo": "acme_typo:plugn"},
        modules={"acme_typo": detector_plugin("typo")},
    )

    registry = load_registry()

    [broken] = broken_for(registry, "acme-typo")
    assert broken.error.startswith("AttributeError")
    assert registry.names("detector") == BUILT_IN_DETECTORS


@pytest.mark.parametrize(
    ("returns", "problem"),
    [
        pytest.param("Detector", "returned type, expected a list of classes", id="class-not-list"),
        pytest.param("None", "returned NoneType, expected a list", id="none"),
        pytest.param("{'garbage': Detector}", "returned dict, expected a list", id="dict"),
        pytest.param("[Detector()]", "which is not a class", id="instance"),
        pytest.param("['garbage']", "'garbage', which is not a class", id="string"),
        pytest.param("[type('Nameless', (Detector,), {'name': None})]", "got None", id="no-name"),
        pytest.param("[type('Loud', (Detector,), {'name': 'LOUD'})]", "got 'LOUD'", id="bad-name"),
        pytest.param(
            "[type('NoScore', (), {'name': 'no-score', 'fit': lambda self, s: self})]",
            "NoScore is not a detector: it has no score()",
            id="no-score",
        ),
        pytest.param(
            "[type('Empty', (), {'name': 'empty'})]",
            "Empty is not a detector: it has no fit, score()",
            id="no-fit-no-score",
        ),
        pytest.param(
            "[type('Odd', (Detector,), {'name': 'odd', 'params_model': dict})]",
            "Odd.params_model must be a pydantic model class, got <class 'dict'>",
            id="params-model-not-pydantic",
        ),
    ],
)
def test_hook_that_returns_garbage_is_reported_and_skipped(plugin_site, returns, problem):
    plugin_site.install(
        "acme-garbage",
        entry_points={"junk": "acme_garbage"},
        modules={"acme_garbage": detector_plugin("never-listed", returns)},
    )
    install_good(plugin_site)

    registry = load_registry()

    [broken] = broken_for(registry, "acme-garbage")
    assert broken.plugin == "junk.clutterscope_detectors()"
    assert problem in broken.error
    assert registry.names("detector") == sorted(["good", *BUILT_IN_DETECTORS])


def test_one_bad_item_does_not_hide_the_good_ones_returned_beside_it(plugin_site):
    plugin_site.install(
        "acme-mixed",
        entry_points={"mixed": "acme_mixed"},
        modules={"acme_mixed": detector_plugin("mixed", "[42, Detector]")},
    )

    registry = load_registry()

    assert "42, which is not a class" in broken_for(registry, "acme-mixed")[0].error
    assert registry.get("detector", "mixed").distribution == "acme-mixed"


def test_hook_that_raises_is_reported_and_the_plugins_other_hooks_still_work(plugin_site):
    source = (
        detector_plugin("unreachable", "[1 / 0]")
        + "\n\nclass Planner:\n    name = 'sideways'\n\n    def plan(self, *args):\n"
        + "        return []\n\n\n@hookimpl\ndef clutterscope_planners():\n    return [Planner]\n"
    )
    plugin_site.install(
        "acme-raises", entry_points={"r": "acme_raises"}, modules={"acme_raises": source}
    )
    install_good(plugin_site)

    registry = load_registry()

    [broken] = broken_for(registry, "acme-raises")
    assert broken.plugin == "r.clutterscope_detectors()"
    assert broken.error.startswith("ZeroDivisionError")
    assert registry.get("planner", "sideways").distribution == "acme-raises"
    assert registry.names("detector") == sorted(["good", *BUILT_IN_DETECTORS])


def test_hookimpl_with_an_unknown_hook_name_is_broken(plugin_site):
    typo = detector_plugin("typo").replace(
        "def clutterscope_detectors", "def clutterscope_detector"
    )
    install_good(plugin_site, "acme-after")  # installed first: registered after the typo
    plugin_site.install("acme-typo", entry_points={"t": "acme_typo"}, modules={"acme_typo": typo})
    install_good(plugin_site, "acme-before", name="before")  # installed last: registered first

    registry = load_registry()

    [broken] = broken_for(registry, "acme-typo")
    assert broken.plugin == "t"
    assert "unknown hook 'clutterscope_detector'" in broken.error
    assert registry.names("detector") == sorted(["before", "good", *BUILT_IN_DETECTORS])


def test_plugin_with_an_unknown_hook_keeps_none_of_its_hooks(plugin_site):
    source = detector_plugin("half") + "\n\n@hookimpl\ndef clutterscope_planner():\n    return []\n"
    plugin_site.install("acme-half", entry_points={"h": "acme_half"}, modules={"acme_half": source})

    registry = load_registry()

    assert "unknown hook 'clutterscope_planner'" in broken_for(registry, "acme-half")[0].error
    assert registry.names("detector") == BUILT_IN_DETECTORS


def test_hookimpl_with_arguments_the_spec_lacks_is_broken(plugin_site):
    source = detector_plugin("greedy").replace(
        "def clutterscope_detectors():", "def clutterscope_detectors(config):"
    )
    plugin_site.install(
        "acme-greedy", entry_points={"g": "acme_greedy"}, modules={"acme_greedy": source}
    )

    registry = load_registry()

    assert "config" in broken_for(registry, "acme-greedy")[0].error
    assert registry.names("detector") == BUILT_IN_DETECTORS


def test_two_entry_points_naming_one_module_register_it_once(plugin_site):
    plugin_site.install(
        "acme-twice",
        entry_points={"one": "acme_twice", "two": "acme_twice"},
        modules={"acme_twice": detector_plugin("twice")},
    )

    registry = load_registry()

    assert registry.get("detector", "twice").distribution == "acme-twice"
    [broken] = broken_for(registry, "acme-twice")
    assert "already registered" in broken.error


# -- conflicts and unknown names -------------------------------------------------------------


def test_two_plugins_claiming_one_name_raise_a_conflict_naming_both_distributions(plugin_site):
    install_good(plugin_site, "acme-first", name="shared")
    install_good(plugin_site, "acme-second", name="shared")

    registry = load_registry()

    with pytest.raises(PluginConflictError) as raised:
        registry.get("detector", "shared")
    assert "acme-first" in str(raised.value)
    assert "acme-second" in str(raised.value)
    with pytest.raises(PluginConflictError):
        registry.detector("shared")
    [group] = registry.conflicts()
    assert sorted(e.distribution for e in group) == ["acme-first", "acme-second"]
    assert registry.detector("rx") is RXDetector  # the rest of the registry is unaffected


def test_plugin_claiming_a_builtin_name_conflicts_with_clutterscope(plugin_site):
    install_good(plugin_site, "acme-rx", name="rx")

    with pytest.raises(PluginConflictError, match=r"clutterscope .*acme-rx|acme-rx .*clutterscope"):
        load_registry().get("detector", "rx")


def test_plugin_offering_the_builtin_class_itself_is_no_conflict(plugin_site):
    source = (
        "from clutterscope.detectors import RXDetector\n"
        "from clutterscope.plugins import hookimpl\n\n\n"
        "@hookimpl\ndef clutterscope_detectors():\n    return [RXDetector]\n"
    )
    plugin_site.install(
        "acme-reexport", entry_points={"re": "acme_re"}, modules={"acme_re": source}
    )

    registry = load_registry()

    assert registry.detector("rx") is RXDetector
    assert registry.conflicts() == []


def test_unknown_name_raises_and_lists_what_is_available(plugin_site):
    install_good(plugin_site)

    registry = load_registry()

    with pytest.raises(
        UnknownPluginError, match=r"unknown detector 'nope'; available: good, kmeans-ae, rx"
    ):
        registry.detector("nope")
    with pytest.raises(UnknownPluginError, match="unknown planner 'nope'; available: radial-push"):
        registry.planner("nope")
    with pytest.raises(LookupError):  # the whole family is a LookupError, as KeyError is
        registry.get("driver", "arm/nope")
    assert issubclass(UnknownPluginError, PluginError)


NEEDS_AN_EXTRA = """
from clutterscope.core import require_installed
from clutterscope.plugins import hookimpl


class Detector:
    name = "needy"

    @classmethod
    def check_dependencies(cls):
        require_installed(["surely_not_installed_anywhere"], extra="needy", feature="needy")

    def fit(self, scene):
        return self

    def score(self, scene):
        raise NotImplementedError


@hookimpl
def clutterscope_detectors():
    return [Detector]
"""


def test_class_missing_an_optional_dependency_is_listed_and_refused_naming_the_extra(
    plugin_site,
):
    plugin_site.install(
        "acme-needy", entry_points={"needy": "acme_needy"}, modules={"acme_needy": NEEDS_AN_EXTRA}
    )

    registry = load_registry()

    assert registry.names("detector") == ["kmeans-ae", "needy", "rx"]
    assert registry.broken == ()
    with pytest.raises(PluginUnavailableError) as raised:
        registry.detector("needy")
    assert str(raised.value) == (
        "needy needs surely_not_installed_anywhere, which is not installed: "
        "pip install 'clutterscope[needy]'"
    )
    assert isinstance(raised.value, PluginError)
    assert isinstance(raised.value.__cause__, MissingDependencyError)
    assert registry.detector("kmeans-ae").__name__ == "KMeansAutoencoderDetector"  # torch is here


# -- cycle-event observers -------------------------------------------------------------------

OBSERVER = """
from clutterscope.plugins import hookimpl

received = []


@hookimpl
def clutterscope_cycle_event(event):
    received.append(event)
"""

FAILING_OBSERVER = """
from clutterscope.plugins import hookimpl


@hookimpl
def clutterscope_cycle_event(event):
    raise RuntimeError("observer on fire")
"""


@pytest.mark.parametrize("failing_first", [True, False], ids=["failing-first", "failing-last"])
def test_failing_observer_does_not_raise_from_notify_and_others_still_get_the_event(
    plugin_site, caplog, failing_first
):
    installs = [
        ("acme-failing", "acme_failing", FAILING_OBSERVER),
        ("acme-observer", "acme_observer", OBSERVER),
    ]
    if failing_first:  # the distribution installed last is found first
        installs.reverse()
    for distribution, module, source in installs:
        plugin_site.install(distribution, entry_points={"obs": module}, modules={module: source})
    registry = load_registry()
    import acme_observer

    event = {"event": "orchestrator.cycle.started", "run": "r1"}
    with caplog.at_level(logging.ERROR, logger="clutterscope.plugins"):
        registry.notify(event)

    assert acme_observer.received == [event]
    [record] = [r for r in caplog.records if "acme-failing" in r.getMessage()]
    assert record.exc_info is not None and "observer on fire" in str(record.exc_info[1])


def test_observer_that_takes_no_event_argument_is_still_called(plugin_site):
    source = OBSERVER.replace("append(event)", "append('called')").replace("(event)", "()")
    plugin_site.install(
        "acme-bare", entry_points={"obs": "acme_bare"}, modules={"acme_bare": source}
    )
    registry = load_registry()
    import acme_bare

    registry.notify({"event": "orchestrator.cycle.started"})

    assert acme_bare.received == ["called"]
