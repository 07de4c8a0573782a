"""Studies built on evsim's public API (compose + run): the presets of conf/experiment/ that need
code. Installed as ``evsim.studies``; the library never imports them."""
