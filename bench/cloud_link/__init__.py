"""The emulated cellular link between the EPC and the cloud planner (issue 18): a proxy of
ours on the bench's clock (see :mod:`bench.cloud_link.proxy` for why not netem)."""
