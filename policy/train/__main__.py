"""`python -m policy.train key=value ...` (also under torchrun): `bindgen train` with its error handling."""

from policy.train.cli import main

raise SystemExit(main())
