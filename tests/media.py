"""Test media made on the fly: small mp4 videos (PyAV) and image folders."""
from __future__ import annotations

import numpy as np


def write_mp4(path, frames: np.ndarray, fps: int = 10) -> None:
    """frames [N, H, W, 3] uint8 (H, W even) -> an H.264 mp4."""
    import av

    with av.open(str(path), "w") as container:
        st = container.add_stream("libx264", rate=fps)
        st.width, st.height = frames.shape[2], frames.shape[1]
        st.pix_fmt = "yuv420p"
        st.options = {"crf": "10"}
        for arr in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format="rgb24")):
                container.mux(pkt)
        for pkt in st.encode():
            container.mux(pkt)


def write_png(path, arr: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(arr).save(path)
