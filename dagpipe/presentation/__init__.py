"""What a person reads: the HTML report of runs, the drawn DAG (``show``) and the stages' reference
(``describe``). The top layer under the command line; Markdown tables of metrics are
:mod:`dagpipe.tables`, which every layer writes.
"""
