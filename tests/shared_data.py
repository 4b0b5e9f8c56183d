"""Where the real star frames some tests read are kept, outside the repository (they carry their
own licence): the folder named by ``$HIL_SHARED_DIR``, else ``shared/`` beside the checkout, which
is where CI puts it. Either holds ``data/esa-tetra3/*.tiff``, the eight ESA tetra3 frames (image
credit ESA/Gustav Pettersson, CC BY-SA 3.0 IGO). Where neither has them, the tests that need them
skip and say why (:data:`TETRA3_MISSING`)."""

import os
from pathlib import Path


def shared_dir() -> Path:
    """``$HIL_SHARED_DIR`` when it holds ``data/``, else ``shared/`` beside the checkout."""
    beside = Path(__file__).resolve().parents[1].parent / "shared"
    env = os.environ.get("HIL_SHARED_DIR")
    if env and (Path(env) / "data").is_dir():
        return Path(env)
    return beside


TETRA3_DIR = shared_dir() / "data" / "esa-tetra3"

#: The reason a test that needs the ESA tetra3 frames gives when it skips without them.
TETRA3_MISSING = (f"the ESA tetra3 frames are not in {TETRA3_DIR}: set HIL_SHARED_DIR to the shared folder "
                  "that holds data/esa-tetra3, or put that folder beside the checkout as shared/")
