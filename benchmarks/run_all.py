"""Run every ratio benchmark (``make bench``); results go to benchmarks/results/*.json."""

import bench_closed_loop
import bench_convert
import bench_convert_123d
import bench_convert_scale
import bench_data
import bench_decoder
import bench_ema
import bench_lane_index
import bench_metrics
import bench_report
import bench_reweighting
import bench_storage
import bench_train
import gpu_step

if __name__ == "__main__":
    bench_data.main()
    bench_storage.main()
    bench_convert.main()
    bench_convert_123d.main()
    bench_convert_scale.main()
    bench_lane_index.main()
    bench_reweighting.main()
    bench_train.main()
    bench_ema.main()
    bench_decoder.main()
    bench_metrics.main()
    bench_report.main()
    bench_closed_loop.main()
    gpu_step.main()
