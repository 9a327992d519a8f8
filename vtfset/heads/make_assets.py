"""Rewrite the stand-in head and detail decoder assets: `python -m vtfset.heads.make_assets [FOLDER]`
(default: the bundled vtfset/assets). The tests regenerate them and compare with what ships."""

import sys
from pathlib import Path

from vtfset.heads.standin import ASSET_DIR, STANDIN_ASSET
from vtfset.heads.standin_build import write_standin_asset
from vtfset.heads.standin_detail import write_detail_decoder

if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else ASSET_DIR
    print(write_standin_asset(target / STANDIN_ASSET.name))
    print(write_detail_decoder(target))
