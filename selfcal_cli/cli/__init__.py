"""The thin click CLI: ``main`` (the ``selfcal`` group and its one error handler), ``options``
(shared options), ``commands`` (the list), one module per command. Commands parse options, call
one pipeline function of :mod:`selfcal_cli.pipelines` and print its summary."""
