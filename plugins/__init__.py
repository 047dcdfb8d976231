"""The built-in svflash stages (distribution ``svflash``, import name ``svflash_plugins``).

Each module registers its stages with ``svflash.registry.register`` and is listed in the
``svflash.plugins`` entry-point group of svflash's setup.cfg, exactly as a third-party
plugin would be; the core never imports these modules by name.
"""
