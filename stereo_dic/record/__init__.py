"""The one writer of run folders: ``stereo-dic process --out`` and ``stereo-dic run --out``.

``folder`` (the layout, job.json, checks, the calibration copy), ``results`` (the results bag
and the frame records), ``ledger`` (what became of every pair), ``summary`` (summary.json and
the liveness of a running test), ``live`` (the test folder a live graph records into, written
on a thread of its own). Imports only ``core`` and ``ros``: the nodes and the CLI build on it.
"""
