"""Sensor codecs: the bytes of stored camera images and LiDAR sweeps, to and from arrays.

Adapters, the synthetic world, the models' data loader and the renderers all read and write
sensor payloads through this package, so each format has one encoder and one decoder.
"""
