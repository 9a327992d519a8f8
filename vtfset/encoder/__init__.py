"""The encoder: the DECA-compatible ONNX contract, its precisions and the stand-in encoder's training (model packs: vtfset/packs/)."""
