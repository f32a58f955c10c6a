"""Where the metric networks' pretrained weights come from, and how they are checked.

Lookup order (docs/metrics.md §5): ``--weights-dir``, then the torch hub cache
(``$TORCH_HOME/hub/checkpoints``, default ``~/.cache/torch/hub/checkpoints``), then any
weight-specific places (the dnnlib cache for StyleGAN-V's I3D, the ``lpips``/``torchmetrics``
package folders for the LPIPS linear layers). Nothing is downloaded unless asked (``download=True``,
the CLI's ``--download``): the file is fetched with urllib to a temporary name, its SHA-256 checked,
and only then renamed into place. A missing file raises one ``MissingWeightsError`` naming the
file, the folders searched and the URL.

Alternatives (the two FVD detectors): ``find_first`` looks for every alternative in
``--weights-dir`` before any cache, so a file the user points at always wins over one a cache
happens to hold.

Hashes: where the full SHA-256 is published (the LPIPS linear layers) it is checked in full; where
only torch-hub's name convention carries a prefix (``…-6726825d.pth``) the prefix is checked.
``verify`` is True (check every file), False (check none: unit tests of the loaders), or a set
of file names whose check is skipped (the CLI's ``--unsafe-skip-weight-hashes FILE,…``: tests that
save random weights under real names); every other file keeps its check. Results record
``verified: false`` for each skipped file.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import tempfile
import urllib.request
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from gevrm_cli.errors import DatasetFormatError, GevrmError, MissingWeightsError
from gevrm_cli.utils import sha256_file

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WeightSpec:
    """One pretrained file: its name on disk, where to get it, and what its hash must be."""

    filename: str
    """File name looked up in each search folder."""
    url: str | None
    """Where to download it from (None: no direct URL, e.g. a Google Drive file)."""
    sha256: str | None = None
    """Full SHA-256 when published."""
    sha256_prefix: str | None = None
    """torch-hub style prefix carried in the file name (``-<hex>.``) when only that is known."""
    extra_globs: tuple[str, ...] = ()
    """Extra ``folder/pattern`` globs to search (``~`` and env vars expanded)."""
    package_files: tuple[tuple[str, str], ...] = ()
    """(package, relative path) pairs: a copy shipped inside an installed package."""


FID_INCEPTION = WeightSpec(
    "pt_inception-2015-12-05-6726825d.pth",
    "https://github.com/mseitzer/pytorch-fid/releases/download/fid_weights/pt_inception-2015-12-05-6726825d.pth",
    sha256_prefix="6726825d",
)
ALEXNET = WeightSpec(
    "alexnet-owt-7be5be79.pth",
    "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth",
    sha256_prefix="7be5be79",
)
LPIPS_ALEX_LIN = WeightSpec(
    "alex.pth",
    "https://github.com/richzhang/PerceptualSimilarity/raw/master/lpips/weights/v0.1/alex.pth",
    sha256="df73285e35b22355a2df87cdb6b70b343713b667eddbda73e1977e0c860835c0",
    package_files=(
        ("lpips", "weights/v0.1/alex.pth"),
        ("torchmetrics", "functional/image/lpips_models/alex.pth"),
    ),
)
I3D_TORCHSCRIPT = WeightSpec(
    "i3d_torchscript.pt",
    "https://www.dropbox.com/s/ge9e5ujwgetktms/i3d_torchscript.pt?dl=1",
    extra_globs=(
        "${DNNLIB_CACHE_DIR}/downloads/*_i3d_torchscript.pt",
        "~/.cache/dnnlib/downloads/*_i3d_torchscript.pt",
    ),
)
# VideoGPT/DIGAN's port of the same tf.hub I3D, piergiaj key layout (loads into fvd.I3D).
I3D_VIDEOGPT = WeightSpec(
    "i3d_pretrained_400.pt",
    None,
    extra_globs=("~/.cache/videogpt/i3d_pretrained_400.pt",),
)
VIDEOGPT_I3D_SOURCE = "Google Drive id 1mQK8KD8G6UWRa5t87SRMm5PVXtlpneJT (VideoGPT/DIGAN)"
KNOWN_WEIGHTS = (FID_INCEPTION, ALEXNET, LPIPS_ALEX_LIN, I3D_TORCHSCRIPT, I3D_VIDEOGPT)
"""Every file the metrics can load (names accepted by ``--unsafe-skip-weight-hashes``)."""

Verify = bool | Collection[str]
"""True: check every hash; False: none; a collection of file names: all but those."""


def should_verify(verify: Verify, filename: str) -> bool:
    """Whether ``filename``'s hash is checked under ``verify``."""
    if isinstance(verify, bool):
        return verify
    return filename not in verify


@dataclass(frozen=True)
class ResolvedWeights:
    """A weight file found on disk, with the hash actually computed."""

    spec: WeightSpec
    path: Path
    sha256: str
    verified: bool
    """True when a known hash (full or prefix) was checked and matched."""

    def to_dict(self) -> dict[str, object]:
        return {
            "file": self.spec.filename,
            "path": str(self.path),
            "sha256": self.sha256,
            "verified": self.verified,
        }


def hub_checkpoint_dir() -> Path:
    """``<torch.hub.get_dir()>/checkpoints`` — honours $TORCH_HOME and torch.hub.set_dir()."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def search_dirs(weights_dir: str | Path | None) -> list[Path]:
    dirs = [Path(weights_dir).expanduser()] if weights_dir is not None else []
    return [*dirs, hub_checkpoint_dir()]


def _candidates(spec: WeightSpec, weights_dir: str | Path | None) -> tuple[list[Path], list[str]]:
    paths, searched = [], []
    for d in search_dirs(weights_dir):
        paths.append(d / spec.filename)
        searched.append(str(d))
    for pattern in spec.extra_globs:
        expanded = os.path.expanduser(os.path.expandvars(pattern))
        if "$" in expanded:  # an unset variable: skip the pattern
            continue
        folder, glob = os.path.split(expanded)
        searched.append(expanded)
        if os.path.isdir(folder):
            paths.extend(sorted(Path(folder).glob(glob)))
    for package, rel in spec.package_files:
        found = importlib.util.find_spec(package) if "." not in package else None
        searched.append(f"<{package} package>/{rel}")
        if found is not None and found.submodule_search_locations:
            paths.extend(Path(loc) / rel for loc in found.submodule_search_locations)
    return paths, searched


def check_hash(spec: WeightSpec, path: Path, digest: str) -> bool:
    """Raise if a known hash does not match; return whether one was checked."""
    if spec.sha256 is not None:
        if digest != spec.sha256:
            raise GevrmError(
                f"{path}: SHA-256 {digest[:12]}… does not match the published {spec.sha256[:12]}… for {spec.filename}"
            )
        return True
    if spec.sha256_prefix is not None:
        if not digest.startswith(spec.sha256_prefix):
            raise GevrmError(
                f"{path}: SHA-256 {digest[:12]}… does not start with {spec.sha256_prefix} as its name {spec.filename} says"
            )
        return True
    return False


def find_weights(
    spec: WeightSpec, weights_dir: str | Path | None = None, *, download: bool = False, verify: Verify = True
) -> ResolvedWeights:
    """Locate ``spec`` on disk (or download it when ``download``); check its hash unless ``verify`` skips it."""
    paths, searched = _candidates(spec, weights_dir)
    path = next((p for p in paths if p.is_file()), None)
    if path is None:
        if not download or spec.url is None:
            raise MissingWeightsError(spec.filename, searched, spec.url, spec.sha256)
        path = _download(spec, search_dirs(weights_dir)[0])
    return _resolve(spec, path, verify)


def _resolve(spec: WeightSpec, path: Path, verify: Verify) -> ResolvedWeights:
    digest = sha256_file(path)
    check = should_verify(verify, spec.filename)
    verified = check_hash(spec, path, digest) if check else False
    if not check:
        log.info("%s: hash check skipped; results are marked unverified", path)
    elif not verified:
        log.warning("%s: no published hash to check; recorded sha256 %s", path, digest)
    return ResolvedWeights(spec, path, digest, verified)


def find_first(
    specs: Sequence[WeightSpec], weights_dir: str | Path | None = None, *, verify: Verify = True
) -> ResolvedWeights:
    """The first of several alternative files, any of them in ``weights_dir`` before any cache.

    Raises the ``MissingWeightsError`` of the first spec, with every place searched for any of them.
    """
    if weights_dir is not None:
        folder = Path(weights_dir).expanduser()
        for spec in specs:
            if (folder / spec.filename).is_file():
                return _resolve(spec, folder / spec.filename, verify)
    errors: list[MissingWeightsError] = []
    for spec in specs:
        try:
            return find_weights(spec, weights_dir, verify=verify)
        except MissingWeightsError as e:
            errors.append(e)
    searched = list(dict.fromkeys(s for e in errors for s in e.searched))
    first = specs[0]
    raise MissingWeightsError(first.filename, searched, first.url, first.sha256)


def _download(spec: WeightSpec, folder: Path) -> Path:
    """urllib → temporary file in ``folder`` → hash check → rename. Never leaves a partial file."""
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / spec.filename
    fd, tmp = tempfile.mkstemp(prefix=f".{spec.filename}.", suffix=".part", dir=folder)
    h = hashlib.sha256()
    log.info("downloading %s → %s", spec.url, final)
    try:
        with os.fdopen(fd, "wb") as f, urllib.request.urlopen(spec.url, timeout=60) as resp:
            while block := resp.read(1 << 20):
                f.write(block)
                h.update(block)
        check_hash(spec, Path(tmp), h.hexdigest())
        os.replace(tmp, final)
    except OSError as e:
        raise GevrmError(f"{spec.filename}: download from {spec.url} failed: {e}") from e
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return final


def load_torch_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """``torch.load(weights_only=True)`` on CPU; a one-line error for anything that is not a state dict."""
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise DatasetFormatError(
            path, f"cannot be read as a torch state dict ({type(e).__name__}: {e})"
        ) from e
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise DatasetFormatError(path, "is not a state dict of tensors")
    return sd


def load_strict(
    module: torch.nn.Module, state_dict: dict[str, torch.Tensor], source: str | Path, what: str
) -> None:
    """Load with strict=True after checking names and shapes, so a wrong file fails in one clear line.

    BatchNorm ``num_batches_tracked`` counters are unused in eval mode and absent from some old
    checkpoints; missing ones are filled with 0 (torch's own BatchNorm loader does the same for
    pre-1.0 files).
    """
    expected = module.state_dict()
    sd = dict(state_dict)
    for k in expected:
        if k.endswith("num_batches_tracked") and k not in sd:
            sd[k] = torch.zeros((), dtype=torch.long)
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    bad = [
        f"{k} {tuple(sd[k].shape)}≠{tuple(v.shape)}"
        for k, v in expected.items()
        if k in sd and sd[k].shape != v.shape
    ]
    if missing or unexpected or bad:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {unexpected[0]})")
        if bad:
            parts.append(f"{len(bad)} shape mismatches (e.g. {bad[0]})")
        raise DatasetFormatError(source, f"not a {what} state dict: " + "; ".join(parts))
    module.load_state_dict(sd, strict=True)
