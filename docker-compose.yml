# Deployment of the distributed system (router + one container per service).
# The services are being built; until then this file only declares the router.
name: etdeepc
services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "7447:7447"
