"""123D conversion speed (``convert-123d``): frames converted per second with the camera (PNG decode and the
5-frame history) and camera-less, on 6 synthetic-world sequences exported with py123d's writers (a frame every
step), one run, plus the export itself (sequences per second: simulate, render every step, write)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from common import write_result


def main() -> dict:
    from redlight.data.py123d_logs import convert_log, read_log
    from redlight.data.synthetic.export_123d import export_sequence, log_name
    from redlight.data.synthetic.world import WorldConfig, simulate_sequence

    config = WorldConfig()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        logs = [export_sequence(simulate_sequence(0, i, config), Path(tmp), log_name(0, i), "redlight_test", config)
                for i in range(6)]
        export_s = time.perf_counter() - start
        rates = {}
        for label, camera in (("with_images", "pcam_f0"), ("camera_less", None)):
            start, frames = time.perf_counter(), 0
            for log in logs:
                frames += len(convert_log(read_log(log, None, camera), frame_stride=1,
                                          image_size=(64, 128) if camera else None).samples)
            rates[label] = frames / (time.perf_counter() - start)
    return write_result("convert_123d", {
        "frames_per_s_with_images": round(rates["with_images"], 1),
        "frames_per_s_camera_less": round(rates["camera_less"], 1),
        "images_cost_ratio": round(rates["camera_less"] / rates["with_images"], 2),
        "export_sequences_per_s": round(len(logs) / export_s, 2)})


if __name__ == "__main__":
    print(main())
