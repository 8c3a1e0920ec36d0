"""The bus messages the online-learning service reads and writes, as small dataclasses.

Mirrors of the Rust types in ``crates/bus/src/msg.rs`` (``RetrainRequest``, ``DoeRequest``,
``Meas``, ``TrainerStatus``), decoded as strictly as serde's ``deny_unknown_fields`` does (and,
as serde, an ``Option`` field may be left out): an unknown or missing field, a wrong type or a
non-finite number is a :class:`MessageError` naming the field's path
(``data.doe.q_g_slpm[1]``), so a bad request is reported, never trained on.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

SCHEMA_VERSION = 1
MEAS_SCHEMA_VERSION = 2
"""``gaslift.Meas`` 2: the sensors per well, the virtual plant's ground truth apart (``truth``)."""


class MessageError(ValueError):
    """A message that does not decode; the text names the field."""


# ---------------------------------------------------------------------------------------
# Field readers: each names the path of what it reads in its error.


def _obj(v: Any, where: str, required: set[str], optional: frozenset[str] = frozenset()) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise MessageError(f"{where or 'message'}: expected an object, got {type(v).__name__}")
    pre = f"{where}." if where else ""
    unknown = sorted(set(v) - required - optional)
    if unknown:
        raise MessageError(f"{pre}{unknown[0]}: unknown field (known: {', '.join(sorted(required | optional))})")
    missing = sorted(required - set(v))
    if missing:
        raise MessageError(f"{pre}{missing[0]}: missing field")
    return v


def _int(v: Any, where: str, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(f"{where}: expected an integer, got {v!r}")
    if v < lo:
        raise MessageError(f"{where}: must be >= {lo}, got {v}")
    return v


def _float(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError(f"{where}: expected a number, got {v!r}")
    if not math.isfinite(v):
        raise MessageError(f"{where}: not finite ({v})")
    return float(v)


def _str(v: Any, where: str) -> str:
    if not isinstance(v, str):
        raise MessageError(f"{where}: expected a string, got {v!r}")
    return v


def _floats(v: Any, where: str, n: int | None = None) -> list[float]:
    if not isinstance(v, list):
        raise MessageError(f"{where}: expected a list of numbers, got {v!r}")
    if n is not None and len(v) != n:
        raise MessageError(f"{where}: expected {n} numbers, got {len(v)}")
    return [_float(x, f"{where}[{i}]") for i, x in enumerate(v)]


def _version(d: dict[str, Any], where: str, expected: int = SCHEMA_VERSION) -> None:
    v = _int(d["schema_version"], f"{where}.schema_version" if where else "schema_version")
    if v != expected:
        raise MessageError(f"{where + '.' if where else ''}schema_version: {v} is not supported (expected {expected})")


def decode_json(payload: bytes | str, what: str) -> Any:
    try:
        return json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise MessageError(f"{what}: not JSON: {e}") from e


# ---------------------------------------------------------------------------------------


@dataclass
class DoeRequest:
    """``bus::msg::DoeRequest``: a Latin-hypercube DoE on the plant model at a given state."""

    request_id: str
    n_experiments: int
    experiment_s: float
    q_g_slpm: tuple[float, float]
    p_pump_bar: tuple[float, float]
    v_o: list[float] | None
    seed: int
    v_o_end: list[float] | None = None
    noise: bool = True
    chunk_samples: int | None = None
    physics: str | None = None
    """The physics file (TOML text) the design runs on; ``None``: the nominal rig."""
    focus: DoeFocus | None = None
    """A share of the experiments drawn at pump pressures around the operating point."""
    schema_version: int = SCHEMA_VERSION

    def to_json(self) -> dict[str, Any]:
        return {
            "schema_version": self.schema_version,
            "request_id": self.request_id,
            "n_experiments": self.n_experiments,
            "experiment_s": self.experiment_s,
            "q_g_slpm": list(self.q_g_slpm),
            "p_pump_bar": list(self.p_pump_bar),
            "v_o": self.v_o,
            "v_o_end": self.v_o_end,
            "seed": self.seed,
            "noise": self.noise,
            "chunk_samples": self.chunk_samples,
            "physics": self.physics,
            "focus": None if self.focus is None else self.focus.to_json(),
        }

    @classmethod
    def from_json(cls, d: Any, where: str = "doe") -> DoeRequest:
        d = _obj(
            d,
            where,
            {"schema_version", "request_id", "n_experiments", "experiment_s", "q_g_slpm", "p_pump_bar", "seed"},
            frozenset({"v_o", "v_o_end", "noise", "chunk_samples", "physics", "focus"}),
        )
        _version(d, where)
        q = _floats(d["q_g_slpm"], f"{where}.q_g_slpm", 2)
        p = _floats(d["p_pump_bar"], f"{where}.p_pump_bar", 2)
        v_o = None if d.get("v_o") is None else _floats(d["v_o"], f"{where}.v_o")
        v_end = None if d.get("v_o_end") is None else _floats(d["v_o_end"], f"{where}.v_o_end")
        noise = d.get("noise", True)
        if not isinstance(noise, bool):
            raise MessageError(f"{where}.noise: expected true/false, got {noise!r}")
        chunk = d.get("chunk_samples")
        physics = d.get("physics")
        if physics is not None and not isinstance(physics, str):
            raise MessageError(f"{where}.physics: expected the physics file's TOML text or null, got {physics!r}")
        return cls(
            request_id=_str(d["request_id"], f"{where}.request_id"),
            n_experiments=_int(d["n_experiments"], f"{where}.n_experiments"),
            experiment_s=_float(d["experiment_s"], f"{where}.experiment_s"),
            q_g_slpm=(q[0], q[1]),
            p_pump_bar=(p[0], p[1]),
            v_o=v_o,
            v_o_end=v_end,
            seed=_int(d["seed"], f"{where}.seed"),
            noise=noise,
            chunk_samples=None if chunk is None else _int(chunk, f"{where}.chunk_samples"),
            physics=physics,
            focus=None if d.get("focus") is None else DoeFocus.from_json(d["focus"], f"{where}.focus"),
        )


@dataclass
class DoeFocus:
    """``bus::msg::DoeFocus``: ``share`` of the experiments draw the pump pressure from
    ``p_pump_bar`` (around the operating point) instead of the whole range."""

    p_pump_bar: tuple[float, float]
    share: float
    p_pump_now_bar: float | None = None
    """The measured pump pressure the focus is around; ``None``: the middle of ``p_pump_bar``."""

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"p_pump_bar": list(self.p_pump_bar), "share": self.share}
        if self.p_pump_now_bar is not None:
            d["p_pump_now_bar"] = self.p_pump_now_bar
        return d

    @property
    def p_pump_at_bar(self) -> float:
        """Where the hold experiments sit: the measured pump pressure, else the band's middle."""
        if self.p_pump_now_bar is not None:
            return self.p_pump_now_bar
        return 0.5 * (self.p_pump_bar[0] + self.p_pump_bar[1])

    @classmethod
    def from_json(cls, d: Any, where: str = "focus") -> DoeFocus:
        d = _obj(d, where, {"p_pump_bar", "share"}, frozenset({"p_pump_now_bar"}))
        p = _floats(d["p_pump_bar"], f"{where}.p_pump_bar", 2)
        share = _float(d["share"], f"{where}.share")
        now = d.get("p_pump_now_bar")
        if now is not None and not _float(now, f"{where}.p_pump_now_bar") > 0:
            raise MessageError(f"{where}.p_pump_now_bar: expected a pressure > 0 bar a, got {now}")
        if not 0 <= share <= 1:
            raise MessageError(f"{where}.share: expected a fraction in [0, 1], got {share}")
        if not 0 < p[0] < p[1]:
            raise MessageError(f"{where}.p_pump_bar: expected 0 < low < high, got {list(p)}")
        return cls(p_pump_bar=(p[0], p[1]), share=share, p_pump_now_bar=None if now is None else float(now))


WELL_FIELDS = ("q_g_slpm", "q_l_lpm", "p_rh_bar")
"""The sensors of one well: all that a twin or a trainer reads of a sample."""
TRUTH_FIELDS = ("m_g_kg", "m_l_kg", "v_o")
QUALITY_KINDS = ("missing", "out_of_range", "frozen", "gap", "bad", "uncertain", "stale")
"""``bus::msg::QualityKind``: what a data source found wrong with a reading."""
QUALITY_UNSCORED = ("missing", "out_of_range", "bad", "uncertain", "stale")
"""The kinds that are not a measurement to score: the last good value held in its place (or,
for ``uncertain``, a value its server would not vouch for)."""


@dataclass
class WellMeas:
    well: int
    q_g_slpm: float
    q_l_lpm: float
    p_rh_bar: float

    def to_json(self) -> dict[str, Any]:
        return {"well": self.well, **{k: getattr(self, k) for k in WELL_FIELDS}}

    @classmethod
    def from_json(cls, d: Any, where: str) -> WellMeas:
        d = _obj(d, where, {"well", *WELL_FIELDS})
        vals = {k: _float(d[k], f"{where}.{k}") for k in WELL_FIELDS}
        return cls(well=_int(d["well"], f"{where}.well", lo=1), **vals)


@dataclass
class WellTruth:
    """A virtual plant's ground truth of one well: for scoring code only."""

    well: int
    m_g_kg: float
    m_l_kg: float
    v_o: float

    def to_json(self) -> dict[str, Any]:
        return {"well": self.well, **{k: getattr(self, k) for k in TRUTH_FIELDS}}

    @classmethod
    def from_json(cls, d: Any, where: str) -> WellTruth:
        d = _obj(d, where, {"well", *TRUTH_FIELDS})
        vals = {k: _float(d[k], f"{where}.{k}") for k in TRUTH_FIELDS}
        return cls(well=_int(d["well"], f"{where}.well", lo=1), **vals)


@dataclass
class Meas:
    """``bus::msg::Meas``: one plant sample, its sensors and (a virtual plant's, for scoring
    only) ground truth, which the trainer never reads."""

    run_id: str
    seq: int
    t_s: float
    p_pump_bar: float
    wells: list[WellMeas]
    truth: list[WellTruth] | None = None
    quality: list[dict[str, str]] | None = None
    """A data source's flags (``{"signal": "well1.q_l_lpm", "kind": "missing"}``), if any."""
    schema_version: int = MEAS_SCHEMA_VERSION

    def flagged(self, name: str) -> bool:
        """Whether the reading ``name`` is a held value (missing or out of range): not a
        measurement to train or score on."""
        return any(f["signal"] == name and f["kind"] in QUALITY_UNSCORED for f in self.quality or [])

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "schema_version": self.schema_version,
            "run_id": self.run_id,
            "seq": self.seq,
            "t_s": self.t_s,
            "p_pump_bar": self.p_pump_bar,
            "wells": [w.to_json() for w in self.wells],
        }
        if self.truth is not None:
            out["truth"] = {"wells": [w.to_json() for w in self.truth]}
        if self.quality:
            out["quality"] = {"flags": list(self.quality)}
        return out

    @classmethod
    def from_json(cls, d: Any, where: str = "meas") -> Meas:
        d = _obj(
            d, where, {"schema_version", "run_id", "seq", "t_s", "p_pump_bar", "wells"}, frozenset({"truth", "quality"})
        )
        _version(d, where, MEAS_SCHEMA_VERSION)
        if not isinstance(d["wells"], list):
            raise MessageError(f"{where}.wells: expected a list, got {d['wells']!r}")
        truth = None
        if d.get("truth") is not None:
            t = _obj(d["truth"], f"{where}.truth", {"wells"})
            if not isinstance(t["wells"], list):
                raise MessageError(f"{where}.truth.wells: expected a list, got {t['wells']!r}")
            truth = [WellTruth.from_json(w, f"{where}.truth.wells[{i}]") for i, w in enumerate(t["wells"])]
        quality = None
        if d.get("quality") is not None:
            q = _obj(d["quality"], f"{where}.quality", {"flags"})
            if not isinstance(q["flags"], list):
                raise MessageError(f"{where}.quality.flags: expected a list, got {q['flags']!r}")
            quality = []
            for i, f in enumerate(q["flags"]):
                f = _obj(f, f"{where}.quality.flags[{i}]", {"signal", "kind"})
                if f["kind"] not in QUALITY_KINDS:
                    raise MessageError(f"{where}.quality.flags[{i}].kind: {f['kind']!r} is not one of {QUALITY_KINDS}")
                quality.append({"signal": _str(f["signal"], f"{where}.quality.flags[{i}].signal"), "kind": f["kind"]})
        return cls(
            run_id=_str(d["run_id"], f"{where}.run_id"),
            seq=_int(d["seq"], f"{where}.seq"),
            t_s=_float(d["t_s"], f"{where}.t_s"),
            p_pump_bar=_float(d["p_pump_bar"], f"{where}.p_pump_bar"),
            wells=[WellMeas.from_json(w, f"{where}.wells[{i}]") for i, w in enumerate(d["wells"])],
            truth=truth,
            quality=quality,
        )


@dataclass
class OfflineDoe:
    """``RetrainData::OfflineDoe``: simulate this DoE on the plant model."""

    doe: DoeRequest

    mode = "offline_doe"

    def to_json(self) -> dict[str, Any]:
        return {"mode": self.mode, "doe": self.doe.to_json()}


@dataclass
class ProcessData:
    """``RetrainData::ProcessData``: collected samples ``from_seq..=to_seq``, inline or recorded."""

    from_seq: int
    to_seq: int
    recording: str | None
    samples: list[Meas] | None

    mode = "process_data"

    def to_json(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "from_seq": self.from_seq,
            "to_seq": self.to_seq,
            "recording": self.recording,
            "samples": None if self.samples is None else [m.to_json() for m in self.samples],
        }


def _data_from_json(d: Any, where: str) -> OfflineDoe | ProcessData:
    if not isinstance(d, dict):
        raise MessageError(f"{where}: expected an object, got {type(d).__name__}")
    mode = d.get("mode")
    if mode == "offline_doe":
        d = _obj(d, where, {"mode", "doe"})
        return OfflineDoe(DoeRequest.from_json(d["doe"], f"{where}.doe"))
    if mode == "process_data":
        d = _obj(d, where, {"mode", "from_seq", "to_seq"}, frozenset({"recording", "samples"}))
        rec = d.get("recording")
        if rec is not None:
            rec = _str(rec, f"{where}.recording")
        samples = d.get("samples")
        if samples is not None:
            if not isinstance(samples, list):
                raise MessageError(f"{where}.samples: expected a list of Meas, got {type(samples).__name__}")
            samples = [Meas.from_json(m, f"{where}.samples[{i}]") for i, m in enumerate(samples)]
        return ProcessData(
            from_seq=_int(d["from_seq"], f"{where}.from_seq"),
            to_seq=_int(d["to_seq"], f"{where}.to_seq"),
            recording=rec,
            samples=samples,
        )
    raise MessageError(f"{where}.mode: expected 'offline_doe' or 'process_data', got {mode!r}")


@dataclass
class RetrainRequest:
    """``bus::msg::RetrainRequest`` (``twin/retrain``)."""

    request_id: str
    run_id: str
    seq: int
    t_s: float
    posterior_version: int
    wells: list[int]
    data: OfflineDoe | ProcessData
    init_version: int | None = None
    """Start the retrained wells' networks from this posterior version's (``None``: the serving one's)."""
    schema_version: int = SCHEMA_VERSION

    def to_json(self) -> dict[str, Any]:
        out = {
            "schema_version": self.schema_version,
            "request_id": self.request_id,
            "run_id": self.run_id,
            "seq": self.seq,
            "t_s": self.t_s,
            "posterior_version": self.posterior_version,
            "wells": list(self.wells),
            "data": self.data.to_json(),
        }
        if self.init_version is not None:
            out["init_version"] = self.init_version
        return out

    def to_bytes(self) -> bytes:
        return json.dumps(self.to_json()).encode()

    @classmethod
    def from_json(cls, d: Any) -> RetrainRequest:
        d = _obj(
            d,
            "",
            {"schema_version", "request_id", "run_id", "seq", "t_s", "posterior_version", "wells", "data"},
            frozenset({"init_version"}),
        )
        _version(d, "")
        if not isinstance(d["wells"], list):
            raise MessageError(f"wells: expected a list of well numbers, got {d['wells']!r}")
        wells = [_int(w, f"wells[{i}]") for i, w in enumerate(d["wells"])]
        return cls(
            request_id=_str(d["request_id"], "request_id"),
            run_id=_str(d["run_id"], "run_id"),
            seq=_int(d["seq"], "seq"),
            t_s=_float(d["t_s"], "t_s"),
            posterior_version=_int(d["posterior_version"], "posterior_version"),
            wells=wells,
            data=_data_from_json(d["data"], "data"),
            init_version=None if d.get("init_version") is None else _int(d["init_version"], "init_version"),
        )

    @classmethod
    def from_bytes(cls, payload: bytes | str) -> RetrainRequest:
        return cls.from_json(decode_json(payload, "retrain request"))


def request_id_of(payload: bytes | str) -> str | None:
    """The ``request_id`` of an undecodable request, if it can be read at all (for the report)."""
    try:
        rid = json.loads(payload).get("request_id")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None
    return rid if isinstance(rid, str) else None


TRAINER_STATES = ("ready", "accepted", "progress", "pushed", "failed")
TRAINER_STATUS_SCHEMA_VERSION = 2
"""``gaslift.TrainerStatus`` 2: the ``progress`` heartbeat with its ``steps`` count."""


@dataclass
class TrainerStatus:
    """``bus::msg::TrainerStatus`` (``trainer/status``), published by the service."""

    trainer_id: str
    state: str
    request_id: str | None = None
    detail: str = ""
    version: int | None = None
    wall_s: float | None = None
    steps: int | None = None
    schema_version: int = TRAINER_STATUS_SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.state not in TRAINER_STATES:
            raise MessageError(f"state: expected one of {', '.join(TRAINER_STATES)}, got {self.state!r}")
        if self.wall_s is not None and not math.isfinite(self.wall_s):
            raise MessageError(f"wall_s: not finite ({self.wall_s})")

    def to_json(self) -> dict[str, Any]:
        return {
            "schema_version": self.schema_version,
            "trainer_id": self.trainer_id,
            "request_id": self.request_id,
            "state": self.state,
            "detail": self.detail,
            "version": self.version,
            "wall_s": self.wall_s,
            "steps": self.steps,
        }

    def to_bytes(self) -> bytes:
        return json.dumps(self.to_json()).encode()

    @classmethod
    def from_json(cls, d: Any) -> TrainerStatus:
        d = _obj(
            d,
            "",
            {"schema_version", "trainer_id", "state"},
            frozenset({"request_id", "detail", "version", "wall_s", "steps"}),
        )
        _version(d, "", TRAINER_STATUS_SCHEMA_VERSION)
        rid = d.get("request_id")
        return cls(
            trainer_id=_str(d["trainer_id"], "trainer_id"),
            request_id=None if rid is None else _str(rid, "request_id"),
            state=_str(d["state"], "state"),
            detail=_str(d.get("detail", ""), "detail"),
            version=None if d.get("version") is None else _int(d["version"], "version"),
            wall_s=None if d.get("wall_s") is None else _float(d["wall_s"], "wall_s"),
            steps=None if d.get("steps") is None else _int(d["steps"], "steps"),
        )

    @classmethod
    def from_bytes(cls, payload: bytes | str) -> TrainerStatus:
        return cls.from_json(decode_json(payload, "trainer status"))
