"""Reporting: `fasa report` turns `fasa eval`'s result folders into Markdown tables, PNG plots and
generated documentation blocks.

- ``args``: the command's arguments (``ReportArgs``);
- ``build``: ``report()``, which assembles the report from the parts below and writes it;
- ``tables``: the Markdown tables and verdict sentences (Table 2 and Table 4 of the paper's shape);
- ``knee``: which schedules keep the baseline's success (the below-the-knee selection);
- ``plots``: the PNG figures;
- ``paper``: the paper's printed rows, read from ``paper_rows.json``;
- ``pages``: the marker blocks of the README and the docs pages that the report fills;
- ``labels``: the names and number formats the others share;
- ``tuned``: every committed `fasa tune` run beside the committed sweep of the same policy (the tune tables).
"""
