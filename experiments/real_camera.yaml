# The camera VLA on real logs converted from 123D (py123d: nuPlan, nuScenes, Waymo, Argoverse 2, CARLA, ...) with
# `redlight data convert-123d --src DIR --out data/real_camera`. Compose after base.yaml and a model, then add a
# condition, e.g.:
#   redlight fit --config experiments/base.yaml --config experiments/model/tiny.yaml \
#       --config experiments/real_camera.yaml --config experiments/full.yaml
# The paper's resolution: convert with --image-size 480 960, use model/paper.yaml and set image_size to match.
data:
  class_path: redlight.data.datamodule.DrivingDataModule
  # The base's SyntheticDataModule arguments (num_workers, val_max_frames) do not carry over.
  prior_init_args: discard
  init_args:
    path: data/real_camera
    batch_size: 32
    # The frames' size the model is configured for; a dataset converted at another size is refused.
    image_size: [64, 128]
model:
  vla:
    vision:
      enabled: true
