"""Saving: files written by atomic saves (their mode, temporary files left by a killed save, errors), and the
codec of safe loading (registering kinds, unknown kinds, a round trip of every kind, the shipped models)."""

from __future__ import annotations

import collections
import errno
import json
import os
import stat
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th

import sb3_diskill.saving.atomic as atomic
from sb3_diskill import SVSL, DiSkilL
from sb3_diskill.common.black_box_algorithm import BlackBoxAlgorithm
from sb3_diskill.common.loading import safe_custom_objects, saved_class
from sb3_diskill.diskill import MPPolicy
from sb3_diskill.moe.projections import TrustRegionProjection
from sb3_diskill.saving import codec
from sb3_diskill.saving.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from sb3_diskill.saving.codec import SPEC_KEY, describe, rebuild, register_kind, registered_kinds
from sb3_diskill.svsl.punishment import BallDistancePunishment, BoxDistancePunishment, NearestValidPunishment
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"
POSIX = pytest.mark.skipif(os.name != "posix", reason="file modes and umask are POSIX")


@pytest.fixture
def umask():
    """``os.umask``, for a test to set the process umask with; the previous umask is restored afterwards."""
    previous = os.umask(0o022)
    yield os.umask
    os.umask(previous)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.suffix == ".tmp")


# ------------------------------------------------------------------------------------------------------- 1. modes
@POSIX
@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002, 0o277], ids=["022", "077", "002", "277"])
def test_atomic_saves_give_the_mode_of_a_plain_open(tmp_path, umask, mask):
    umask(mask)
    with open(tmp_path / "plain.txt", "w") as file:
        file.write("x")
    expected = mode(tmp_path / "plain.txt")
    assert expected == 0o666 & ~mask
    atomic_write_text(tmp_path / "config.json", "{}")
    atomic_write_bytes(tmp_path / "model.zip", b"zip")
    with atomic_path(tmp_path / "evaluations.npz") as tmp, open(tmp, "wb") as file:
        np.savez(file, results=np.zeros(3))
    for name in ("config.json", "model.zip", "evaluations.npz"):
        assert mode(tmp_path / name) == expected, name


@POSIX
def test_replacing_a_file_gives_it_the_mode_of_a_new_file(tmp_path, umask):
    umask(0o022)
    target = tmp_path / "summary.json"
    atomic_write_text(target, "old")
    target.chmod(0o600)
    atomic_write_text(target, "new")
    assert target.read_text() == "new" and mode(target) == 0o644


@POSIX
def test_a_saved_model_is_0644_under_umask_022(tmp_path, umask):
    umask(0o022)
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)
    model.save(tmp_path / "model")  # goes through atomic_path (BlackBoxAlgorithm.save)
    assert mode(tmp_path / "model.zip") == 0o644
    assert DiSkilL.load(tmp_path / "model.zip").num_timesteps == 0


# ---------------------------------------------------------------------------------- 2. temporaries of killed saves
KILLED_SAVE = textwrap.dedent(
    """
    import os, sys
    from sb3_diskill.saving.atomic import atomic_path
    tmp = atomic_path(sys.argv[1]).__enter__()
    tmp.write_bytes(b"x" * 1_000_000)
    os._exit(9)  # dies before the rename, running no cleanup (as SIGKILL would)
    """
)


def test_the_next_save_removes_the_temporary_file_of_a_killed_save(tmp_path):
    target = tmp_path / "model.zip"
    atomic_write_bytes(target, b"old")
    result = subprocess.run([sys.executable, "-c", KILLED_SAVE, str(target)], stderr=subprocess.PIPE)
    assert result.returncode == 9, result.stderr.decode()
    (left,) = temporaries(tmp_path)
    assert left.startswith(".model.zip.") and left.endswith(".tmp")
    assert target.read_bytes() == b"old"
    atomic_write_bytes(target, b"new")
    assert temporaries(tmp_path) == [] and target.read_bytes() == b"new"


def test_a_save_removes_only_the_temporary_files_of_its_own_target(tmp_path):
    target = tmp_path / "model.zip"
    stale = [".model.zip.k3_x9q2z.tmp", ".model.zip.0123abcd.tmp"]  # tempfile.mkstemp's names, and ours
    kept = [
        ".model.zip.x.k3_x9q2z.tmp",  # a temporary file of the target model.zip.x
        ".other.zip.k3_x9q2z.tmp",  # of another target
        ".model.zip.backup.tmp",  # not a temporary name
        ".model.zip.k3_x9q2z.tmp.bak",
        "model.zip.k3_x9q2z.tmp",
        ".model.zip",
    ]
    for name in stale + kept:
        (tmp_path / name).write_bytes(b"junk")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".model.zip.k3_x9q2z.tmp").write_bytes(b"junk")  # another folder
    atomic_write_bytes(target, b"data")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*kept, "model.zip", "sub"])
    assert (tmp_path / "sub" / ".model.zip.k3_x9q2z.tmp").exists()


@pytest.mark.skipif(atomic.fcntl is None, reason="a running save is recognised by its flock")
def test_a_save_leaves_the_temporary_file_of_a_running_save_alone(tmp_path):
    target = tmp_path / "model.zip"
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"first")
        atomic_write_bytes(target, b"second")  # a concurrent save of the same target
        assert tmp.read_bytes() == b"first"
    assert target.read_bytes() == b"first" and temporaries(tmp_path) == []


def test_a_failed_rename_leaves_the_target_and_no_temporary_file(tmp_path, monkeypatch):
    target = tmp_path / "model.zip"
    atomic_write_bytes(target, b"old")

    def broken_replace(src, dst):
        raise OSError(errno.EIO, "Input/output error", src, dst)

    monkeypatch.setattr(atomic.os, "replace", broken_replace)
    with pytest.raises(OSError):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old" and temporaries(tmp_path) == []


# ------------------------------------------------------------------------------------------------------- 3. errors
def assert_names_target(error: pytest.ExceptionInfo, target: Path) -> None:
    assert str(target) in str(error.value) and ".tmp" not in str(error.value)
    assert error.value.filename == str(target) or error.value.filename is None
    assert isinstance(error.value.__cause__, OSError)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_saving_where_no_file_can_be_created_names_the_target(tmp_path):
    target = Path("/proc/self/model.zip")
    with pytest.raises(FileNotFoundError) as error:
        atomic_write_text(target, "x")
    assert_names_target(error, target)
    assert error.value.__cause__.filename.endswith(".tmp")  # the temporary file, which the user never named
    with pytest.raises(FileNotFoundError) as error:
        DiSkilL("MPPolicy", BANDIT, seed=0, **TINY).save(target)
    assert_names_target(error, target)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs POSIX permissions, not root")
def test_saving_into_a_read_only_folder_names_the_target(tmp_path):
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(PermissionError) as error:
            atomic_write_text(folder / "summary.json", "{}")
    finally:
        folder.chmod(0o755)
    assert_names_target(error, folder / "summary.json")


def test_a_failed_rename_names_the_target(tmp_path, monkeypatch):
    target = tmp_path / "folder"
    target.mkdir()
    with pytest.raises(OSError) as error:  # a file cannot replace a folder
        atomic_write_text(target, "x")
    assert_names_target(error, target)
    assert temporaries(tmp_path) == []

    def broken_replace(src, dst):
        raise OSError("disk gone")  # no errno: the message is kept, with the target

    monkeypatch.setattr(atomic.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk gone") as error:
        atomic_write_text(tmp_path / "config.json", "{}")
    assert_names_target(error, tmp_path / "config.json")


def test_an_error_of_the_writer_names_the_target_when_it_named_the_temporary_file(tmp_path):
    target = tmp_path / "evaluations.npz"
    with pytest.raises(PermissionError) as error, atomic_path(target) as tmp:
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp))
    assert_names_target(error, target)
    other = tmp_path / "elsewhere.txt"
    with pytest.raises(FileNotFoundError) as error, atomic_path(target):
        other.read_text()  # an error about another file is the block's own: left as it is
    assert error.value.filename == str(other) and error.value.__cause__ is None
    assert not target.exists() and temporaries(tmp_path) == []


# ------------------------------------------------------------------------------------------- 4. the codec's kinds
class Point:
    """A user's saveable type (registered in a test only)."""

    def __init__(self, x: float, y: float) -> None:
        self.x, self.y = x, y


@pytest.fixture
def registry(monkeypatch):
    """The codec's registry, restored after the test (kinds registered by the test are dropped)."""
    monkeypatch.setattr(codec, "_KINDS", dict(codec._KINDS))
    monkeypatch.setattr(codec, "_BY_TYPE", dict(codec._BY_TYPE))
    return codec


def _describe_point(point: Point, _) -> dict:
    return {"x": point.x, "y": point.y}


def _rebuild_point(spec: codec.Spec) -> Point:
    return Point(spec.number("x"), spec.number("y"))


def test_a_registered_type_round_trips_and_a_second_registration_is_refused(registry):
    register_kind("Point", Point, _describe_point, _rebuild_point)
    description = describe({"p": Point(1.0, 2)})
    assert description == {"kind": "dict", "items": {"p": {"kind": "Point", "x": 1.0, "y": 2}}}
    point = rebuild(json.loads(json.dumps(description)), {}, "test")["p"]
    assert type(point) is Point and (point.x, point.y) == (1.0, 2.0)
    with pytest.raises(ValueError, match="Point is already registered, as the description kind 'Point'"):
        register_kind("Point2", Point, _describe_point, _rebuild_point)
    with pytest.raises(ValueError, match="kind 'Point' is already registered"):
        register_kind("Point", type("Other", (), {}), _describe_point, _rebuild_point)
    for name, cls in (("TrustRegionProjection", type("Other", (), {})), ("Projection", TrustRegionProjection)):
        with pytest.raises(ValueError, match="already registered"):  # the shipped kinds too
            register_kind(name, cls, _describe_point, _rebuild_point)
    assert registered_kinds()["TrustRegionProjection"] is TrustRegionProjection
    assert describe(Point.__new__(type("Sub", (Point,), {}))) is None  # a subclass may hold more: not described
    reloaded = type("Point", (), {"__module__": Point.__module__, "__qualname__": Point.__qualname__})
    register_kind("Point", reloaded, _describe_point, _rebuild_point)  # importlib.reload's new class replaces it
    assert registered_kinds()["Point"] is reloaded and describe(Point(0, 0)) is None


def test_an_unknown_kind_in_a_file_is_refused_naming_it(tmp_path):
    DiSkilL("MPPolicy", BANDIT, seed=0, **TINY).save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as source, zipfile.ZipFile(tmp_path / "new.zip", "w") as target:
        for name in source.namelist():
            content = source.read(name)
            if name == "data":
                data = json.loads(content)
                data[SPEC_KEY]["projection"] = {"kind": "ProjectionOfTheFuture", "bound": 1.0}
                content = json.dumps(data).encode()
            target.writestr(name, content)
    with pytest.raises(ValueError, match="entry 'projection': unknown description kind 'ProjectionOfTheFuture'"):
        DiSkilL.load(tmp_path / "new.zip", safe=True)


def _examples() -> dict[str, object]:
    """One value of every registered kind (policy classes of DiSkilL)."""
    from gymnasium import spaces
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    return {
        "json": 0.25,
        "dict": {"a": [1, 2], "b": None},
        "list": [1, "x"],
        "tuple": (1.5, True),
        "ndarray": np.arange(6, dtype=np.int32).reshape(2, 3),
        "deque": collections.deque([{"r": 1.0, "l": 2}], maxlen=3),
        "Generator": np.random.default_rng(7),
        "Box": spaces.Box(-np.ones(3, dtype=np.float32), np.ones(3, dtype=np.float32)),
        "ConstantSchedule": ConstantSchedule(0.1),
        "LinearSchedule": LinearSchedule(1e-3, 0.0, 0.5),
        "FloatSchedule": FloatSchedule(LinearSchedule(1.0, 0.1, 1.0)),
        "policy_class": MPPolicy,
        "activation": th.nn.Tanh,
        "optimizer": th.optim.Adam,
        "TrustRegionProjection": TrustRegionProjection("w2", 0.1, 0.02),
        "BoxDistancePunishment": BoxDistancePunishment(np.zeros(2), np.ones(2), 5.0),
        "BallDistancePunishment": BallDistancePunishment(0.5, np.array([1.0, -1.0]), 3.0),
        "NearestValidPunishment": NearestValidPunishment(np.arange(6.0).reshape(3, 2), 2.0, 16),
    }


def test_every_registered_kind_round_trips():
    examples = _examples()
    assert sorted(examples) == sorted(registered_kinds())  # a new kind needs an example here
    aliases = DiSkilL.policy_aliases
    for name, value in examples.items():
        description = describe(value, aliases)
        assert description is not None and description["kind"] == name
        rebuilt = rebuild(json.loads(json.dumps(description)), aliases, name)
        assert type(rebuilt) is type(value), name
        assert describe(rebuilt, aliases) == description, name  # every saved field came back
    assert rebuild(describe(MPPolicy, aliases), aliases, "policy") is MPPolicy
    generator = rebuild(describe(examples["Generator"]), {}, "rng")
    assert generator.random() == np.random.default_rng(7).random()  # the same stream, not only the same state
    contexts = np.array([[2.0, 0.5], [0.5, 0.5]])
    for name in ("BoxDistancePunishment", "BallDistancePunishment", "NearestValidPunishment"):
        rebuilt = rebuild(describe(examples[name]), {}, name)
        np.testing.assert_array_equal(rebuilt(contexts), examples[name](contexts))


def test_an_svsl_model_with_a_punishment_loads_safely_through_the_base_class(tmp_path):
    punishment = BallDistancePunishment(0.5, np.array([0.1, 0.2]), 4.0)
    paper = {"add_component_every": 20, "fine_tune_every": 5, "max_components": 4}  # the entry's: no warning
    model = SVSL("MPPolicy", BANDIT, seed=0, samples_per_component=16, context_punishment=punishment, **paper)
    model.save(tmp_path / "svsl.zip")
    loaded = BlackBoxAlgorithm.load(tmp_path / "svsl.zip", safe=True)  # the class that saved it loads it
    assert type(loaded) is SVSL and type(loaded.context_punishment) is BallDistancePunishment
    assert vars(loaded.context_punishment).keys() == vars(punishment).keys()
    np.testing.assert_array_equal(loaded.context_punishment.center, punishment.center)
    assert (loaded.context_punishment.radius, loaded.context_punishment.scale) == (0.5, 4.0)


# ------------------------------------------------------------------------------------- 5. files saved before now
REPOSITORY = Path(__file__).resolve().parents[1]
SHIPPED = sorted(REPOSITORY.glob("trained/*/*/*.zip"))
CAMPAIGN = sorted(REPOSITORY.glob("results/**/model.zip"))


def _algorithm_of(path: Path) -> type | None:
    """The class that saved a model file (None: not one of ours, e.g. rl-zoo3's PPO)."""
    with zipfile.ZipFile(path) as archive:
        return saved_class(json.loads(archive.read("data")).get("_algorithm_class"))


def test_the_shipped_models_are_there():
    assert len([path for path in SHIPPED if _algorithm_of(path) is not None]) >= 11  # 4 tasks x 3 algorithms, - 1


@pytest.mark.parametrize("path", SHIPPED, ids=[str(p.relative_to(REPOSITORY)) for p in SHIPPED])
def test_every_shipped_model_loads_with_safe_true(path: Path):
    algorithm = _algorithm_of(path)
    if algorithm is None:
        pytest.skip("not saved by an algorithm of this package (rl-zoo3's PPO)")
    model = algorithm.load(path, safe=True)
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    assert model.num_timesteps == data["num_timesteps"] and model.policy_class in algorithm.policy_aliases.values()
    assert isinstance(model.projection, TrustRegionProjection)
    assert model.predict(model.observation_space.sample()[None], deterministic=True)[0].shape[0] == 1


@pytest.mark.skipif(not CAMPAIGN, reason="no campaign results in this checkout")
def test_every_campaign_model_rebuilds_without_unpickling():
    """The campaign's models (``results/``) give every pickled entry from plain data (what ``safe=True`` hands SB3)."""
    ours = [(path, _algorithm_of(path)) for path in CAMPAIGN]
    ours = [(path, algorithm) for path, algorithm in ours if algorithm is not None]
    assert ours
    for path, algorithm in ours:
        objects = safe_custom_objects(path, algorithm.policy_aliases)
        assert isinstance(objects["projection"], TrustRegionProjection), path
        assert objects["policy_class"] in algorithm.policy_aliases.values(), path


# ------------------------------------------------------------------------------------------- 6. the old module name
def test_the_old_safe_io_names_are_the_new_objects():
    import sb3_diskill.common.safe_io as safe_io
    from sb3_diskill.common import loading
    from sb3_diskill.evaluate import paths, policy_kwargs

    homes = {name: loading for name in ("REBUILT_ON_LOAD", "SafeLoading", "read_model_data")}
    homes.update({"safe_custom_objects": loading, "SPEC_KEY": codec, "describe": codec, "describe_attributes": codec})
    homes.update({"rebuild": codec, **{name: atomic for name in atomic.__all__}})
    assert sorted(homes) == sorted(safe_io.__all__)
    for name, home in homes.items():
        assert getattr(safe_io, name) is getattr(home, name), name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        safe_io.nothing  # noqa: B018
    # the names that went up to evaluate/ are not re-exported (no import from common up to evaluate): the error
    # names their module
    for name, home in {"eval_policy_kwargs": policy_kwargs, "resolve_inside": paths}.items():
        with pytest.raises(AttributeError, match=f"{name} moved to {home.__name__}"):
            getattr(safe_io, name)


def test_nothing_in_the_package_imports_the_old_safe_io():
    import ast

    importers = []
    for path in (REPOSITORY / "sb3_diskill").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{alias.name}" for alias in node.names]
            if "sb3_diskill.common.safe_io" in names:
                importers.append(str(path.relative_to(REPOSITORY)))
    assert importers == []
