"""The pack kinds vtfset knows: a new kind is one module declaring a `PackKind` and one entry here."""

from . import deca, standin

KINDS = {kind.name: kind for kind in (standin.KIND, deca.KIND)}
