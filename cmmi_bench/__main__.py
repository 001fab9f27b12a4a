"""``python -m cmmi_bench`` runs the command line."""

from cmmi_bench.cli.app import main

main()
