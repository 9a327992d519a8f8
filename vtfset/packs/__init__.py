"""Model packs: a folder with a `pack.toml` naming its files (encoder, detail decoder, head, Face Mesh
embedding) and their sha256, and the kinds of pack (registry.py) with what each provides.

    pack = load_pack("standin")                  # or a folder; checksums verified
    head = pack_head(pack)                       # the kind's head, with the pack's Face Mesh embedding
    pack_kind(pack.kind).regions(pack, None)     # the trainer's vertex-metric regions for its head
"""

from .embedding import EmbeddingError, read_embedding, write_embedding
from .files import (BUNDLED, DECA_FRAMING, KINDS, REQUIRED_ROLES, ROLES, ModelPack, PackError, load_pack, resolve,
                    sha256_of, write_pack)
from .kinds import MESH_EMBEDDING, PackKind, RegionsUnavailable, pack_albedo, pack_head, pack_kind

__all__ = ["BUNDLED", "DECA_FRAMING", "KINDS", "MESH_EMBEDDING", "REQUIRED_ROLES", "ROLES", "EmbeddingError", "ModelPack",
           "PackError", "PackKind", "RegionsUnavailable", "load_pack", "pack_albedo", "pack_head", "pack_kind",
           "read_embedding", "resolve", "sha256_of", "write_embedding", "write_pack"]
