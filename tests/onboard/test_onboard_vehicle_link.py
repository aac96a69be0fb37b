"""`VehicleLink` (homing.deploy.vehicle_link): the real link and the tests' fake both implement
it, and it names exactly what the controller, the recorder and the status reporter use."""

from __future__ import annotations

import ast
import dataclasses
import inspect
from pathlib import Path

import pytest
from onboard_fakes import FakeVehicle, Tel  # tests/onboard (conftest.py puts it on sys.path)

import homing.deploy
from homing.deploy.vehicle_link import LinkTelemetry, PoseTelemetry, TelemetryLike, VehicleLink
from homing.firmware_bridge import LinkConfig, MavlinkLink, SafetyLimits, Telemetry

DEPLOY = Path(homing.deploy.__path__[0])
MEMBERS = ("arm", "begin_homing", "close", "end_homing", "goto", "guided_mode", "hold",
           "named_value_float", "pilot_override", "set_mode", "stand_by", "status_text",
           "takeoff", "telemetry", "wait_settled")


def protocol_members(protocol: type) -> list[str]:
    return sorted(name for name in vars(protocol) if not name.startswith("_"))


def signature_problem(wanted: inspect.Signature, have: inspect.Signature) -> str | None:
    """Why a method with signature `have` cannot be called as `wanted` is (None: it can):
    every parameter of `wanted` must be there, by name and in order, taking the same kind of
    argument; any further parameter must have a default."""
    want = [p for p in wanted.parameters.values() if p.name != "self"]
    got = [p for p in have.parameters.values() if p.name != "self"]
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    for i, w in enumerate(want):
        if i >= len(got):
            return f"missing parameter {w.name}"
        if got[i].name != w.name or (w.kind in positional) != (got[i].kind in positional):
            return f"parameter {i + 1} is {got[i]}, wanted {w}"
    for extra in got[len(want):]:
        if extra.default is inspect.Parameter.empty and extra.kind not in (
                inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD):
            return f"extra parameter {extra.name} has no default"
    return None


def implementation_problems(cls: type, instance: object) -> list[str]:
    """Every VehicleLink member that `cls` lacks or has with an incompatible signature."""
    problems = []
    for name in protocol_members(VehicleLink):
        wanted = inspect.getattr_static(VehicleLink, name)
        try:
            have = inspect.getattr_static(cls, name)
        except AttributeError:
            if isinstance(wanted, property) and name in vars(instance):
                continue   # an attribute set in __init__
            problems.append(f"{name}: missing")
            continue
        if isinstance(wanted, property):
            if callable(have) and not isinstance(have, property):
                problems.append(f"{name}: a method, wanted an attribute")
            continue
        if not callable(have):
            problems.append(f"{name}: not a method")
            continue
        problem = signature_problem(inspect.signature(wanted), inspect.signature(have))
        if problem:
            problems.append(f"{name}: {problem}")
    return problems


def offline_link() -> MavlinkLink:
    # a real MavlinkLink without a port (as tests/bridge/test_bridge_receive_path.py does)
    return MavlinkLink(LinkConfig(url="udpin:127.0.0.1:9"), SafetyLimits(), None)


def test_the_protocol_names_what_deploy_uses_of_the_vehicle() -> None:
    assert protocol_members(VehicleLink) == sorted(MEMBERS)


@pytest.mark.parametrize("cls, make", [(MavlinkLink, offline_link),
                                       (FakeVehicle, lambda: FakeVehicle(1.0, 2.0))],
                         ids=["MavlinkLink", "FakeVehicle"])
def test_the_real_link_and_the_fake_implement_it(cls: type, make) -> None:
    assert implementation_problems(cls, make()) == []


def test_the_fake_passes_the_runtime_check() -> None:
    # (an unconnected MavlinkLink cannot: its guided_mode needs an autopilot; see above)
    assert isinstance(FakeVehicle(1.0, 2.0), VehicleLink)
    assert not isinstance(Tel(), VehicleLink)


def test_the_check_catches_a_missing_member_and_a_wrong_signature() -> None:
    class Incomplete(FakeVehicle):
        def wait_settled(self, target) -> bool:   # no tol_m, timeout_s
            return True

        def named_value_float(self, name: str, value: float, unit: str) -> None:
            pass

    problems = implementation_problems(Incomplete, Incomplete(0.0, 0.0))
    assert problems == ["named_value_float: extra parameter unit has no default",
                        "wait_settled: missing parameter tol_m"]
    assert "arm: missing" in implementation_problems(Tel, Tel())


def test_telemetry_carries_every_field_deploy_reads() -> None:
    wanted = set(inspect.get_annotations(TelemetryLike)) | set(
        inspect.get_annotations(PoseTelemetry))
    assert set(inspect.get_annotations(LinkTelemetry)) == set()   # only the two it joins
    bridge = {f.name for f in dataclasses.fields(Telemetry)}
    assert wanted <= bridge
    assert wanted <= {f.name for f in dataclasses.fields(Tel)}


def _vehicle_attributes(path: Path) -> set[str]:
    """The attributes read of `vehicle` / `self.vehicle` in a module."""
    used = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.Attribute):
            continue
        base = node.value
        if (isinstance(base, ast.Name) and base.id == "vehicle") or (
                isinstance(base, ast.Attribute) and base.attr == "vehicle"
                and isinstance(base.value, ast.Name) and base.value.id == "self"):
            used.add(node.attr)
    return used


def test_the_controller_recorder_and_reporter_use_only_the_protocol() -> None:
    used = set()
    for module in ("controller.py", "recorder.py", "status.py", "home.py"):
        attributes = _vehicle_attributes(DEPLOY / module)
        assert attributes <= set(MEMBERS), (module, attributes - set(MEMBERS))
        used |= attributes
    assert used == set(MEMBERS)   # and every member is used by one of them
