"""Command-line front end of brdffit, installed as ``brdffit.cli`` (the library never imports it)."""
