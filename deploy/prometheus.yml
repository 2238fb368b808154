# Prometheus scrape config for a quadnav cluster whose processes run with --metrics-port 9100
# (docs/deployment.md, "Metrics and health"). On compose, the service names resolve on the
# cluster's network; elsewhere put each machine's address.
scrape_configs:
  - job_name: learner
    scrape_interval: 15s
    static_configs:
      - targets: ["learner:9100"]
  - job_name: actor
    scrape_interval: 15s
    dns_sd_configs:  # every replica of the compose service
      - names: ["actor"]
        type: A
        port: 9100
  - job_name: evaluator
    scrape_interval: 15s
    static_configs:
      - targets: ["evaluator:9100"]
  - job_name: router  # docker-compose.router.yml; no target where there is no router
    scrape_interval: 15s
    dns_sd_configs:
      - names: ["router"]
        type: A
        port: 9100
