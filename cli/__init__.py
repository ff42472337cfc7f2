"""Command-line front end of brdffit (the library never imports this package)."""
