"""The browser studio (``mpmtorch-studio``): app layer over the same library calls and run directories as the CLI.

``runs``, ``uploads``, ``views``, ``compare``, ``downloads`` and ``playground`` hold the server-side logic and need no
web framework; ``app`` is the NiceGUI page (``pip install 'mpmtorch[studio]'``). Nothing runs at import.
"""
