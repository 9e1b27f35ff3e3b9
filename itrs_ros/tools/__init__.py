"""
Programs over the nodes.

``bringup`` (a graph from a params file), ``cli`` (service calls from a shell),
``main_job`` (train, score, unload, record), ``smoke`` (the middleware check), ``bag``
(reading episode bags) and ``bag_import`` (bags to a store).
"""
