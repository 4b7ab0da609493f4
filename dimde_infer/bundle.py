"""Model bundle loader: manifest, integrity check (format version + sha256) and onnxruntime sessions.

A bundle is a folder with ``static_net.onnx``, ``dynamic_net.onnx``, ``iebins_step.onnx`` and
``manifest.json`` (docs/ARCHITECTURE.md, "Bundle"). This module needs numpy and onnxruntime only;
it never imports torch or onnx.

CPU threading: the runtime chains three sessions per frame (static net, dynamic net, T IEBins
steps). By default each session owns an intra-op pool whose threads keep spinning after their
session returns, stealing the cores from the next session. Measured on the 2-core development
machine (shared with other jobs, so absolute figures are noisy), "cpu" preset at 640x192, static +
dynamic + 5 steps per frame, 2 threads, median ms over 25 frames per run, interleaved runs
(3 for the default, 5 for the others):
per-session pools with spinning (default) 447-750; one process-wide pool
(`set_global_thread_pool_sizes` + `use_per_session_threads = False`) 260-522; per-session pools
with `session.intra_op.allow_spinning = 0` 86-268, the fastest in every round. So
`create_sessions` uses per-session pools without spinning; it also needs no process-global state
(a global pool can be sized once per process, before the first session).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import onnxruntime as ort

from dimde_infer.errors import BundleError
from dimde_infer.iebins import IEBinsConfig

FORMAT_VERSION = "dimde-bundle/1"
MANIFEST_NAME = "manifest.json"
GRAPH_NAMES = ("static_net", "dynamic_net", "iebins_step")
# docs/ARCHITECTURE.md, "The three graphs": input and output names of each graph, in order.
GRAPH_IO: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "static_net": (("image",), ("disp", "depth", "depth_lr", "context", "hidden0")),
    "dynamic_net": (("image", "motion"), ("disp", "depth")),
    "iebins_step": (("context", "hidden", "centres"), ("prob", "depth", "sigma", "hidden_out")),
}
PROVIDERS = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: name, shape (ints, or strings for dynamic axes), element type."""

    name: str
    shape: tuple[int | str, ...]
    dtype: str = "float32"


@dataclass(frozen=True)
class GraphInfo:
    """One graph of the bundle: file name, sha256 (hex), I/O specs, size and cost figures."""

    file: str
    sha256: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    size_bytes: int | None = None
    params: int | None = None
    gflops: float | None = None


@dataclass(frozen=True)
class InputSize:
    """Net input size in pixels (both divisible by 32)."""

    height: int
    width: int


@dataclass(frozen=True)
class Normalize:
    """Image normalisation (x / 255 - mean) / std, per RGB channel."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]


@dataclass(frozen=True)
class DepthRange:
    """Depth range in metres of the model's scale."""

    d_min: float
    d_max: float


@dataclass(frozen=True)
class IEBinsInfo:
    """IEBins settings of the bundle (bins, default steps T, elastic rule, head resolution/channels)."""

    n_bins: int
    default_iterations: int
    kappa: float
    init_width_ratio: float
    min_width_ratio: float
    stride: int
    context_channels: int
    hidden_channels: int


@dataclass(frozen=True)
class Manifest:
    """Contents of manifest.json (docs/ARCHITECTURE.md, "Bundle")."""

    format: str
    name: str
    input_size: InputSize
    dynamic_size: bool
    normalize: Normalize
    depth_range: DepthRange
    iebins: IEBinsInfo
    flow_scale: float
    intrinsics_norm: tuple[tuple[float, float, float], ...]
    opset: int
    precision: Mapping[str, str]
    graphs: Mapping[str, GraphInfo]
    training: Mapping[str, Any] = field(default_factory=dict)
    parity: Mapping[str, Any] = field(default_factory=dict)
    export: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (tuples become lists when dumped)."""
        return _jsonable(asdict(self))

    def to_json(self) -> str:
        """Manifest as indented JSON text (keys in a fixed order)."""
        return json.dumps(self.to_dict(), indent=2) + "\n"


def _jsonable(obj: Any) -> Any:
    """Recursively turn tuples into lists and mappings into dicts."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def _get(d: Mapping[str, Any], key: str, where: str) -> Any:
    """d[key], or BundleError naming the missing manifest field."""
    if not isinstance(d, Mapping) or key not in d:
        raise BundleError(f"{MANIFEST_NAME}: missing field '{where}{key}'")
    return d[key]


def _tensor_specs(items: Any, where: str) -> tuple[TensorSpec, ...]:
    """Parse a list of {name, shape, dtype} dicts."""
    if not isinstance(items, list):
        raise BundleError(f"{MANIFEST_NAME}: field '{where}' must be a list")
    return tuple(TensorSpec(name=str(_get(t, "name", where + ".")),
                            shape=tuple(_get(t, "shape", where + ".")),
                            dtype=str(t.get("dtype", "float32"))) for t in items)


def _graph_info(d: Mapping[str, Any], where: str) -> GraphInfo:
    """Parse one graphs.<name> entry."""
    return GraphInfo(file=str(_get(d, "file", where)), sha256=str(_get(d, "sha256", where)),
                     inputs=_tensor_specs(_get(d, "inputs", where), where + "inputs"),
                     outputs=_tensor_specs(_get(d, "outputs", where), where + "outputs"),
                     size_bytes=d.get("size_bytes"), params=d.get("params"), gflops=d.get("gflops"))


def manifest_from_dict(d: Mapping[str, Any]) -> Manifest:
    """Build a Manifest from parsed JSON; BundleError naming the first missing or bad field."""
    try:
        m = _parse_manifest(d)
    except (TypeError, ValueError, AttributeError) as exc:
        raise BundleError(f"{MANIFEST_NAME}: malformed field ({exc})") from None
    check_manifest(m)
    return m


def check_manifest(m: Manifest) -> None:
    """Ranges, shapes and finiteness of the values the runtime computes with; BundleError naming the field."""
    def bad(field_: str, why: str) -> BundleError:
        return BundleError(f"{MANIFEST_NAME}: {field_} {why}")

    h, w = m.input_size.height, m.input_size.width
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise bad("input_size", f"must be positive multiples of 32, got {w}x{h}")
    for name, vals in (("normalize.mean", m.normalize.mean), ("normalize.std", m.normalize.std)):
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise bad(name, f"must be 3 finite numbers, got {list(vals)}")
    if min(m.normalize.std) <= 0:
        raise bad("normalize.std", "must be positive")
    dr = m.depth_range
    if not (math.isfinite(dr.d_min) and math.isfinite(dr.d_max) and 0 < dr.d_min < dr.d_max):
        raise bad("depth_range", f"needs 0 < d_min < d_max (finite), got {dr.d_min}, {dr.d_max}")
    ie = m.iebins
    if ie.n_bins < 2:
        raise bad("iebins.n_bins", f"must be >= 2, got {ie.n_bins}")
    if ie.stride not in (4, 8) or h % ie.stride or w % ie.stride:
        raise bad("iebins.stride", f"must be 4 or 8 and divide the input size, got {ie.stride}")
    if not 0 <= ie.default_iterations <= 8:
        raise bad("iebins.default_iterations", f"must be in 0..8, got {ie.default_iterations}")
    for name in ("kappa", "init_width_ratio", "min_width_ratio"):
        v = getattr(ie, name)
        if not (math.isfinite(v) and v > 0):
            raise bad(f"iebins.{name}", f"must be a positive finite number, got {v}")
    if ie.context_channels < 1 or ie.hidden_channels < 1:
        raise bad("iebins", "context_channels and hidden_channels must be >= 1")
    if not (math.isfinite(m.flow_scale) and m.flow_scale > 0):
        raise bad("flow_scale", f"must be a positive finite number, got {m.flow_scale}")
    k = m.intrinsics_norm
    if len(k) != 3 or any(len(r) != 3 for r in k) or not all(math.isfinite(v) for r in k for v in r) \
            or k[0][0] <= 0 or k[1][1] <= 0:
        raise bad("intrinsics_norm", "must be a finite 3x3 matrix with positive focal lengths")


def _parse_manifest(d: Mapping[str, Any]) -> Manifest:
    """The Manifest of parsed JSON, without range checks (check_manifest)."""
    size, norm = _get(d, "input_size", ""), _get(d, "normalize", "")
    rng, ieb = _get(d, "depth_range", ""), _get(d, "iebins", "")
    graphs = _get(d, "graphs", "")
    if not isinstance(graphs, Mapping):
        raise BundleError(f"{MANIFEST_NAME}: field 'graphs' must be an object")
    return Manifest(
        format=str(_get(d, "format", "")), name=str(_get(d, "name", "")),
        input_size=InputSize(int(_get(size, "height", "input_size.")), int(_get(size, "width", "input_size."))),
        dynamic_size=bool(_get(d, "dynamic_size", "")),
        normalize=Normalize(tuple(float(v) for v in _get(norm, "mean", "normalize.")),
                            tuple(float(v) for v in _get(norm, "std", "normalize."))),
        depth_range=DepthRange(float(_get(rng, "d_min", "depth_range.")), float(_get(rng, "d_max", "depth_range."))),
        iebins=IEBinsInfo(**{k: type_(_get(ieb, k, "iebins.")) for k, type_ in _IEBINS_FIELDS.items()}),
        flow_scale=float(_get(d, "flow_scale", "")),
        intrinsics_norm=tuple(tuple(float(v) for v in row) for row in _get(d, "intrinsics_norm", "")),
        opset=int(_get(d, "opset", "")),
        precision={str(k): str(v) for k, v in _get(d, "precision", "").items()},
        graphs={str(k): _graph_info(v, f"graphs.{k}.") for k, v in graphs.items()},
        training=dict(d.get("training", {})), parity=dict(d.get("parity", {})),
        export=dict(d.get("export", {})))


_IEBINS_FIELDS = {"n_bins": int, "default_iterations": int, "kappa": float, "init_width_ratio": float,
                  "min_width_ratio": float, "stride": int, "context_channels": int, "hidden_channels": int}


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_manifest_json(folder: Path) -> dict[str, Any]:
    """Parsed manifest.json of a folder; BundleError if it is missing or not JSON."""
    if not folder.is_dir():
        raise BundleError(f"{folder}: not a model bundle folder")
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(f"{path}: missing (not a model bundle)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: cannot be parsed as JSON ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise BundleError(f"{path}: not a JSON object")
    return data


def load_manifest(folder: str | os.PathLike) -> Manifest:
    """Read and parse manifest.json of a bundle folder (checks the format version, not the hashes)."""
    folder = Path(folder)
    data = _read_manifest_json(folder)
    fmt = data.get("format")
    if fmt != FORMAT_VERSION:
        raise BundleError(f"{folder / MANIFEST_NAME}: format version {fmt!r} is not supported "
                          f"(this runtime reads {FORMAT_VERSION!r})")
    return manifest_from_dict(data)


def verify_bundle(folder: str | os.PathLike) -> Manifest:
    """Check format version, that every graph is present and that its sha256 matches; return the manifest."""
    folder = Path(folder)
    manifest = load_manifest(folder)
    for name in GRAPH_NAMES:
        if name not in manifest.graphs:
            raise BundleError(f"{folder / MANIFEST_NAME}: graph '{name}' is not listed")
        info = manifest.graphs[name]
        path = folder / info.file
        if Path(info.file).name != info.file:
            raise BundleError(f"{folder / MANIFEST_NAME}: graph file name {info.file!r} must be a plain file name")
        if not path.is_file():
            raise BundleError(f"{path}: graph file is missing")
        digest = sha256_file(path)
        if digest != info.sha256:
            raise BundleError(f"{path}: sha256 {digest[:12]}... does not match the manifest's "
                              f"{info.sha256[:12]}... (file changed or corrupt)")
    return manifest


@dataclass(frozen=True)
class Bundle:
    """A verified bundle folder and its manifest."""

    path: Path
    manifest: Manifest
    manifest_sha256: str

    @property
    def name(self) -> str:
        """Bundle name from the manifest."""
        return self.manifest.name

    def iebins_config(self) -> IEBinsConfig:
        """The IEBins arithmetic settings (depths in metres) this bundle was trained with."""
        ieb, rng = self.manifest.iebins, self.manifest.depth_range
        return IEBinsConfig(n_bins=ieb.n_bins, d_min=rng.d_min, d_max=rng.d_max,
                            init_width_ratio=ieb.init_width_ratio, kappa=ieb.kappa,
                            min_width_ratio=ieb.min_width_ratio)

    def graph_path(self, name: str) -> Path:
        """Path of one graph file ('static_net', 'dynamic_net' or 'iebins_step')."""
        if name not in self.manifest.graphs:
            raise BundleError(f"{self.path}: no graph named '{name}' (has {', '.join(self.manifest.graphs)})")
        return self.path / self.manifest.graphs[name].file


def default_bundle_path() -> Path:
    """Folder of the default bundle shipped as package data (dimde_infer/default_bundle/)."""
    return Path(str(resources.files("dimde_infer") / "default_bundle"))


def load_bundle(path: str | os.PathLike | None = None) -> Bundle:
    """Verify and load a bundle folder; None loads the default bundle shipped with the package."""
    if path is None:
        folder = default_bundle_path()
        if not (folder / MANIFEST_NAME).is_file():
            raise BundleError(f"no default model bundle installed at {folder}; pass a bundle folder "
                              f"(make one with dimde-export)")
    else:
        folder = Path(path)
    manifest = verify_bundle(folder)
    return Bundle(path=folder, manifest=manifest, manifest_sha256=sha256_file(folder / MANIFEST_NAME))


# ---------------------------------------------------------------------------------------- sessions

def resolve_providers(provider: str, available: list[str]) -> list[str]:
    """Execution providers to try, best first, always ending with CPU: 'auto'|'cpu'|'cuda'|'tensorrt'."""
    if provider not in ("auto", *PROVIDERS):
        raise BundleError(f"unknown provider {provider!r} (choose auto, cpu, cuda or tensorrt)")
    if provider == "auto":
        order = [PROVIDERS[p] for p in ("tensorrt", "cuda", "cpu")]
        return [p for p in order if p in available] or [PROVIDERS["cpu"]]
    wanted = PROVIDERS[provider]
    if wanted not in available:
        raise BundleError(f"provider '{provider}' is not available in this onnxruntime "
                          f"(has: {', '.join(available)}); install onnxruntime-gpu with CUDA/TensorRT")
    if provider == "tensorrt":
        return [wanted] + [p for p in (PROVIDERS["cuda"], PROVIDERS["cpu"]) if p in available]
    if provider == "cuda":
        return [wanted, PROVIDERS["cpu"]]
    return [wanted]


def tensorrt_options(cache_dir: Path, precision: str) -> dict[str, Any]:
    """TensorRT provider options: engine + timing cache in cache_dir, fp32 I/O, fp16/int8 as the graph says."""
    return {
        "trt_engine_cache_enable": True,
        "trt_engine_cache_path": str(cache_dir),
        "trt_timing_cache_enable": True,
        "trt_timing_cache_path": str(cache_dir),
        # Graph inputs/outputs stay fp32 in every bundle; lower precision lives inside the graph.
        "trt_fp16_enable": precision in ("fp16", "int8"),
        "trt_int8_enable": precision == "int8",
    }


def _session_options(threads: int | None) -> ort.SessionOptions:
    """CPU session options: own intra-op pool of `threads` (None: onnxruntime's default), no spinning."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = int(threads) if threads else 0
    opts.inter_op_num_threads = 1
    # Three sessions run one after the other: a pool that spins after its session returns steals
    # the cores from the next session (measured; see module docstring).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return opts


def default_trt_cache_dir(bundle: Bundle) -> Path:
    """Per-bundle TensorRT engine cache folder under ~/.cache/dimde/trt/ (bundle folders may be read-only)."""
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "dimde" / "trt" / bundle.manifest_sha256[:16]


def create_sessions(bundle: Bundle, provider: str = "auto", threads: int | None = None,
                    cache_dir: str | os.PathLike | None = None) -> dict[str, ort.InferenceSession]:
    """One onnxruntime session per graph, keyed by graph name; provider 'auto' picks TensorRT > CUDA > CPU."""
    if threads is not None and threads < 0:
        raise BundleError(f"threads must be >= 0 (got {threads})")
    providers = resolve_providers(provider, ort.get_available_providers())
    sessions: dict[str, ort.InferenceSession] = {}
    for name in GRAPH_NAMES:
        prov_list: list[Any] = []
        for p in providers:
            if p == PROVIDERS["tensorrt"]:
                trt_dir = Path(cache_dir) if cache_dir else default_trt_cache_dir(bundle)
                trt_dir.mkdir(parents=True, exist_ok=True)
                prov_list.append((p, tensorrt_options(trt_dir, bundle.manifest.precision.get(name, "fp32"))))
            else:
                prov_list.append(p)
        try:
            sess = ort.InferenceSession(str(bundle.graph_path(name)), sess_options=_session_options(threads),
                                        providers=prov_list)
        except Exception as exc:  # onnxruntime raises several exception types for unreadable graphs
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise BundleError(f"{bundle.graph_path(name)}: onnxruntime cannot load it ({msg[:200]})") from None
        _check_io(bundle, name, sess)
        sessions[name] = sess
    return sessions


def _check_io(bundle: Bundle, name: str, sess: ort.InferenceSession) -> None:
    """BundleError if a session's input/output names differ from the contract."""
    want_in, want_out = GRAPH_IO[name]
    got_in = tuple(i.name for i in sess.get_inputs())
    got_out = tuple(o.name for o in sess.get_outputs())
    if got_in != want_in or got_out != want_out:
        raise BundleError(f"{bundle.graph_path(name)}: inputs {got_in} / outputs {got_out} do not match "
                          f"the contract {want_in} / {want_out}")


def session_providers(sessions: Mapping[str, ort.InferenceSession]) -> dict[str, str]:
    """The provider each session actually runs on first (e.g. to report in summary.json)."""
    return {name: sess.get_providers()[0] for name, sess in sessions.items()}
