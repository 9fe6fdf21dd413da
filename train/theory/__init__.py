"""The theory checks of ``python -m train.verify_theory``, one module per study; see train/verify_theory.py."""
