"""Model packs: a folder with a `pack.toml` naming its files and their sha256.

    kind = "standin"            # or "deca": a kind of vtfset/packs/registry.py
    name = "standin"
    version = "2"
    [files.encoder]             # the DECA-compatible encoder (ONNX)
    path = "standin_encoder_v2.onnx"
    sha256 = "..."
    [files.detail_decoder]      # (jaw 3, exp 50, detail 128) -> UV displacement (ONNX)
    [files.head]                # the head model: the stand-in asset (.npz) or FLAME's generic_model.pkl
    [files.encoder_int8]        # optional: the encoder quantised to int8 (`vtfset models quantize`)
    [files.mesh_embedding]      # optional: where Face Mesh's points sit on the head (`vtfset models embed-mesh`)
    [files.landmarks]           # optional, deca: DECA's landmark_embedding.npy (`export-deca --landmarks`)
    [framing]                   # how faces were cropped for the encoder's training (DECA's when absent)
    box_scale = 1.25
    centre_shift = 0.12

Checksums are verified before a pack is used, and a pack's identity (kind, name, version, hashes)
goes into the provenance of everything made with it.
"""

from __future__ import annotations

import hashlib
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..config import build
from ..settings import ConfigError, section, setting
from .registry import KINDS

ROLES = ("encoder", "encoder_int8", "detail_decoder", "head", "landmarks", "mesh_embedding")
REQUIRED_ROLES = ("encoder", "detail_decoder", "head")
BUNDLED = {name: kind.bundled for name, kind in KINDS.items() if kind.bundled is not None}
# DECA's bbox mode: its released encoder was trained on faces framed this way.
DECA_FRAMING = {"box_scale": 1.25, "centre_shift": 0.12}


class PackError(ValueError):
    pass


# pack.toml, declared as the recipe's sections are: one error format, checked by pydantic.
@section
class PackFile:
    path: str = setting("", "the file, relative to the pack folder")
    sha256: str = setting("", "its sha256, as hex")


@section
class Framing:
    """How the faces an encoder was trained on were cropped (the ranges of the recipe's crop keys)."""

    box_scale: float = setting(DECA_FRAMING["box_scale"], "crop side = face-box side x this", min=0.5, max=4.0)
    centre_shift: float = setting(DECA_FRAMING["centre_shift"], "crop centre moved down by this x the side",
                                  min=-1.0, max=1.0)


@section
class PackToml:
    kind: str = setting("", "the pack's kind: a name in vtfset/packs/registry.py (checked when loaded, so a kind "
                            "added to the registry is known)")
    name: str = setting("", "the pack's name (default: its folder's)")
    version: str = setting("", "the pack's version, recorded in provenance")
    framing: Framing = field(default_factory=Framing)
    files: dict = setting({}, "files.<role> tables, each a path and its sha256")


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class ModelPack:
    root: Path
    kind: str
    name: str
    version: str
    files: dict[str, tuple[Path, str]]  # role -> (absolute path, sha256)
    framing: dict[str, float]  # box_scale, centre_shift of the crops the encoder was trained on

    def path(self, role: str) -> Path:
        if role not in self.files:
            raise PackError(f"{self.root / 'pack.toml'}: the pack has no {role!r} file "
                            f"(it has {', '.join(sorted(self.files)) or 'none'})")
        return self.files[role][0]

    def provenance(self, roles: tuple[str, ...] | None = None) -> dict:
        """The pack's identity; `roles`: only those files' checksums (what one stage reads)."""
        return {"kind": self.kind, "name": self.name, "version": self.version,
                "sha256": {role: digest for role, (_, digest) in sorted(self.files.items())
                           if roles is None or role in roles}}


def resolve(ref: str | Path) -> Path:
    """A pack reference from the config: a bundled pack's name, or a folder."""
    if str(ref) in BUNDLED:
        return BUNDLED[str(ref)]
    return Path(ref).expanduser().resolve()


def load_pack(ref: str | Path, verify: bool = True, need: tuple[str, ...] = REQUIRED_ROLES) -> ModelPack:
    root = resolve(ref)
    manifest = root / "pack.toml"
    if not manifest.is_file():
        raise PackError(f"{manifest}: no pack.toml (encode.pack = {str(ref)!r} should name a bundled pack "
                        f"({', '.join(BUNDLED)}) or a folder made by `vtfset models export-deca`)")
    try:
        table = build(PackToml, tomllib.loads(manifest.read_text(encoding="utf-8")), f"{manifest}: ")
        entries = {role: _entry(role, entry, manifest) for role, entry in table.files.items()}
        if table.kind not in KINDS:
            raise PackError(f"{manifest}: kind: got {table.kind!r}, expected one of {', '.join(map(repr, KINDS))}")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise PackError(f"{manifest}: not valid TOML ({e})") from None
    except ConfigError as e:
        raise PackError(str(e)) from None
    files = {}
    for role, entry in entries.items():
        path = _inside(root, entry.path, f"{manifest}: files.{role}")
        if not path.is_file():
            raise PackError(f"{manifest}: files.{role}: {path} is missing")
        if verify:
            digest = sha256_of(path)
            if digest != entry.sha256:
                raise PackError(f"{manifest}: files.{role}: {path.name} has sha256 {digest}, the pack says "
                                f"{entry.sha256}: the file was changed or damaged")
        files[role] = (path, entry.sha256)
    missing = [r for r in need if r not in files]
    if missing:
        raise PackError(f"{manifest}: missing files.{', files.'.join(missing)}")
    return ModelPack(root, table.kind, table.name or root.name, table.version, files,
                     {"box_scale": table.framing.box_scale, "centre_shift": table.framing.centre_shift})


def _entry(role: str, entry: object, manifest: Path) -> PackFile:
    where = f"{manifest}: files.{role}"
    if role not in ROLES:
        raise PackError(f"{where}: unknown role, expected one of {', '.join(ROLES)}")
    if not isinstance(entry, dict) or not {"path", "sha256"} <= set(entry):
        raise PackError(f"{where}: expected a table with path and sha256")
    return build(PackFile, entry, f"{where}.")


def _inside(root: Path, name: object, where: str) -> Path:
    """A pack's file, which must lie inside the pack folder: no absolute path, no `..`, no symlink
    that leads out (a pack is checked and moved as one folder)."""
    if not isinstance(name, str) or not name or Path(name).is_absolute() or ".." in Path(name).parts:
        raise PackError(f"{where}: path {name!r}: expected a file name inside the pack folder")
    path = root / name
    if not path.resolve().is_relative_to(root.resolve()):
        raise PackError(f"{where}: {name} leads outside the pack folder (a symlink?); copy the file in")
    return path


def write_pack(root: Path, kind: str, name: str, version: str, files: dict[str, str],
               framing: dict[str, float] | None = None) -> Path:
    """Write pack.toml for files (role -> path relative to root) already in the folder."""
    if kind not in KINDS:
        raise PackError(f"kind {kind!r}: expected one of {', '.join(KINDS)}")
    import tomli_w  # a TOML writer: a name or path with a quote or a backslash stays one string

    table = {"kind": kind, "name": name, "version": version,
             "framing": {k: float(v) for k, v in (framing or DECA_FRAMING).items()},
             "files": {role: {"path": files[role], "sha256": sha256_of(root / files[role])}
                       for role in ROLES if role in files}}
    path = root / "pack.toml"
    partial = root / "pack.toml.partial"
    partial.write_text(tomli_w.dumps(table), encoding="utf-8")
    os.replace(partial, path)  # a reader never sees half a pack.toml
    return path
