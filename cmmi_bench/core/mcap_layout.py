"""The names cmmi-bench gives its own content in an MCAP recording.

``cmmi-bench export-mcap`` writes them and the MCAP adapter recognises them when it reads an
exported recording back, so the two agree on one definition.
"""

#: Schema name of the per-keyframe message with the sample fields Foxglove has no schema for.
SAMPLE_INFO_SCHEMA = "cmmi_bench.SampleInfo"
#: Media type of the attachments holding a map table (Parquet, ``cmmi_bench.core.schema.MAP_SCHEMA``).
MAP_ATTACHMENT_MEDIA_TYPE = "application/vnd.cmmi-bench.map+parquet"
