"""The PRAGO networks in plain torch (no torch-geometric at run time), scripted with TorchScript.

* :mod:`~prago_cli.networks.refine`: the objectness pose-refinement network (PoserNet++, paper 3.2).
* :mod:`~prago_cli.networks.rago`: the RAGO-style recurrent rotation-averaging network (paper 3.3).
* :mod:`~prago_cli.networks.inputs`: the numpy side: graph tensors from pipeline data or PoserNet graphs.
* :mod:`~prago_cli.networks.weights`: the manifest, checksums and loading of the shipped TorchScript files.
* :mod:`~prago_cli.lab.train`: ``prago train``.

Inside scripted code keep ``typing.List``/``Optional`` annotations (TorchScript does not take ``list[...]``).
"""
