"""Deployment runtime: asynchronous inference, the 50 Hz control loop, safety, robots, policy server.

Only :mod:`tvfdit.runtime.policy_io` (the adapter around a torch policy) imports torch; everything
else here is numpy-only so that the torch-free client (:mod:`tvfdit.client`) can share it. This
package imports nothing eagerly.
"""
