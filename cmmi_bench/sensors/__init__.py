"""Sensor codecs: the bytes of stored camera images and LiDAR sweeps, to and from arrays.

Adapters, the synthetic world, the models' data loader and the renderers all read and write
sensor payloads through this package, so each format has one encoder and one decoder:
:func:`cmmi_bench.sensors.image.read_image` for every stored camera image (JPEG, PNG) and
:func:`cmmi_bench.sensors.point_cloud.decode_point_cloud` for every stored LiDAR sweep
(nuScenes ``.pcd.bin``, PCD ascii/binary, AV2 feather, LAS/LAZ), dispatching on ``SensorRef.format``.
"""
