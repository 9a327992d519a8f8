"""The encode stage's settings (the recipe's [encode] section): which model pack, at what precision."""

from __future__ import annotations


from ..settings import section, setting


@section
class EncodeConfig:
    pack: str = setting("standin", "model pack: 'standin' (bundled) or a pack folder, relative to the recipe file",
                     path_unless=("standin",))
    batch_size: int = setting(32, "frames per encoder batch", min=1, max=4096, speed=True)
    precision: str = setting("auto", "auto: int8 where the pack has a quantised encoder (`vtfset models quantize`) "
                                  "and the CPU has VNNI or AMX, else fp32; fp32; int8; fp16 for a GPU (the fp32 "
                                  "encoder converted at load; slower than fp32 on a CPU)",
                          choices=("auto", "fp32", "int8", "fp16"))
    threads: int = setting(0, "onnxruntime threads per worker; 0 = the cores divided among the workers",
                        min=0, max=256, speed=True)
