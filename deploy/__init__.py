"""Multi-host deployment: network-namespace topologies, TLS/ACL bus profiles, router restarts."""
