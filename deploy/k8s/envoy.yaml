# The session-affinity router. A session's state lives on the one learner replica that created it,
# so every call on a session must reach that replica, and nothing another replica does (die, drain,
# come back) may change where it goes.
#
# Placement is by the session id, not by a hash: each learner runs with SQDM_REPLICA_ID=rN (from
# its StatefulSet pod index, statefulset.yaml) and stamps every session it creates with the id
# `rN-<hex>`. Clients send the id as the `x-sqdm-session-id` request header (gRPC metadata) on
# every call of the session; a route per replica matches the header's prefix `rN-` and sends the
# call to a cluster that holds that one replica and nothing else. When that replica is down the
# call fails with UNAVAILABLE and a message that says so (local_reply_config below); it is never
# sent to another replica, which would answer NOT_FOUND. CreateSession carries no session yet and
# goes to any healthy replica (cluster sqdm_learner), which stamps its own id.
#
# Per-pod clusters resolve the replica's stable DNS name (sqdm-learner-N.sqdm-learner-headless),
# so a restarted pod is found again at its new IP with its sessions on its volume. Adding a
# replica means a new endpoint in sqdm_learner, a new sqdm_learner_rN cluster and a new route
# (scripts/validate-deploy.sh checks they match the StatefulSet's replicas); no existing session
# moves when the replica count changes.
admin:
  # Loopback only: the admin API can change Envoy's state. /ready and /stats/prometheus are
  # re-exposed read-only on the :9902 listener below.
  address:
    socket_address: { address: 127.0.0.1, port_value: 9901 }
static_resources:
  listeners:
    - name: grpc
      address:
        socket_address: { address: 0.0.0.0, port_value: 50051 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: sqdm_grpc
                # gRPC clients speak HTTP/2 in cleartext (h2c) to this listener.
                codec_type: HTTP2
                # A Scan stream is quiet between lines for at most a backward-scan time; a
                # paused microscope may keep it idle for minutes.
                stream_idle_timeout: 600s
                http2_protocol_options:
                  max_concurrent_streams: 256
                access_log:
                  - name: envoy.access_loggers.stdout
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.access_loggers.stream.v3.StdoutAccessLog
                # A call for a session whose replica is down (no host, refused or reset connection)
                # gets UNAVAILABLE naming the replica, so the client waits and retries instead of
                # recreating the session. The message is the gRPC status message (grpc-message).
                local_reply_config:
                  mappers:
                    # CreateSession with no replica up (the first matching mapper wins).
                    - filter:
                        and_filter:
                          filters:
                            - header_filter:
                                header:
                                  name: ":path"
                                  string_match: { exact: /sqdm.learner.v1.Learner/CreateSession }
                            - response_flag_filter:
                                flags: [UH, UF, URX, UC, LR, UR]
                      body_format_override:
                        text_format_source:
                          inline_string: "no learner replica is available for a new session; retry after a short wait (%LOCAL_REPLY_BODY%)"
                    - filter:
                        and_filter:
                          filters:
                            - header_filter:
                                header:
                                  name: x-sqdm-session-id
                                  present_match: true
                            - response_flag_filter:
                                flags: [UH, UF, URX, UC, LR, UR]
                      body_format_override:
                        text_format_source:
                          inline_string: "the replica holding session %REQ(x-sqdm-session-id)% (cluster %UPSTREAM_CLUSTER%) is unavailable; retry after a short wait, it restores the session when it is back (%LOCAL_REPLY_BODY%)"
                route_config:
                  name: sqdm
                  virtual_hosts:
                    - name: sqdm
                      domains: ["*"]
                      routes:
                        # A new session goes to any healthy replica, which stamps its id on it. A
                        # retry on a refused connection or stream is safe: the call did not arrive.
                        - match:
                            path: /sqdm.learner.v1.Learner/CreateSession
                            grpc: {}
                          route:
                            cluster: sqdm_learner
                            timeout: 30s
                            retry_policy:
                              retry_on: connect-failure,refused-stream
                              num_retries: 2
                              retry_host_predicate:
                                - name: envoy.retry_host_predicates.previous_hosts
                                  typed_config:
                                    "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                        # Every call of an existing session: to the replica named by its id, only.
                        - match:
                            prefix: /sqdm.learner.v1.Learner/
                            grpc: {}
                            headers:
                              - name: x-sqdm-session-id
                                string_match: { prefix: r0- }
                          route:
                            cluster: sqdm_learner_r0
                            # A Scan stream lasts a whole scan: no route timeout.
                            timeout: 0s
                        - match:
                            prefix: /sqdm.learner.v1.Learner/
                            grpc: {}
                            headers:
                              - name: x-sqdm-session-id
                                string_match: { prefix: r1- }
                          route:
                            cluster: sqdm_learner_r1
                            # A Scan stream lasts a whole scan: no route timeout.
                            timeout: 0s
                        - match:
                            prefix: /sqdm.learner.v1.Learner/
                            grpc: {}
                            headers:
                              - name: x-sqdm-session-id
                                string_match: { prefix: r2- }
                          route:
                            cluster: sqdm_learner_r2
                            # A Scan stream lasts a whole scan: no route timeout.
                            timeout: 0s
                        # Learner calls with no replica prefix (ListSessions, or an id no replica
                        # issued) and health and reflection: any replica answers them.
                        - match:
                            prefix: /
                            grpc: {}
                          route:
                            cluster: sqdm_learner
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
    - name: admin_readonly
      address:
        socket_address: { address: 0.0.0.0, port_value: 9902 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: admin_readonly
                codec_type: AUTO
                route_config:
                  name: admin_readonly
                  virtual_hosts:
                    - name: admin_readonly
                      domains: ["*"]
                      routes:
                        - match: { path: /ready }
                          route: { cluster: envoy_admin }
                        - match: { path: /stats/prometheus }
                          route: { cluster: envoy_admin }
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    # Every replica: new sessions, ListSessions, health, reflection. Round robin over the healthy
    # ones; with none healthy the call fails (no panic routing to replicas known to be down).
    - name: sqdm_learner
      cluster_type:
        name: envoy.clusters.dns
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.clusters.dns.v3.DnsCluster
          dns_refresh_rate: 5s
          dns_lookup_family: V4_ONLY
      connect_timeout: 2s
      common_lb_config:
        healthy_panic_threshold: { value: 0 }
      load_balancing_policy:
        policies:
          - typed_extension_config:
              name: envoy.load_balancing_policies.round_robin
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.load_balancing_policies.round_robin.v3.RoundRobin
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              connection_keepalive:
                interval: 30s
                timeout: 5s
      # /readyz on the learner's HTTP port: a draining or dead replica gets no new sessions.
      # no_traffic_interval: Envoy checks hosts at `interval` from the start, not every 60 s
      # until the first request.
      health_checks:
        - timeout: 2s
          interval: 2s
          no_traffic_interval: 2s
          unhealthy_interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          http_health_check:
            path: /readyz
            codec_client_type: HTTP1
      load_assignment:
        cluster_name: sqdm_learner
        endpoints:
          - lb_endpoints:
              - endpoint:
                  hostname: sqdm-learner-0.sqdm-learner-headless
                  address:
                    socket_address: { address: sqdm-learner-0.sqdm-learner-headless, port_value: 50051 }
                  health_check_config: { port_value: 8080 }
              - endpoint:
                  hostname: sqdm-learner-1.sqdm-learner-headless
                  address:
                    socket_address: { address: sqdm-learner-1.sqdm-learner-headless, port_value: 50051 }
                  health_check_config: { port_value: 8080 }
              - endpoint:
                  hostname: sqdm-learner-2.sqdm-learner-headless
                  address:
                    socket_address: { address: sqdm-learner-2.sqdm-learner-headless, port_value: 50051 }
                  health_check_config: { port_value: 8080 }
    # Replica r0 alone: the sessions whose id starts with `r0-`. No health check: whether the
    # replica is up is decided by the call itself (a refused connection is UNAVAILABLE at once),
    # so a draining replica still serves its own sessions until it stops.
    - name: sqdm_learner_r0
      cluster_type:
        name: envoy.clusters.dns
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.clusters.dns.v3.DnsCluster
          dns_refresh_rate: 5s
          dns_lookup_family: V4_ONLY
      connect_timeout: 2s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              connection_keepalive:
                interval: 30s
                timeout: 5s
      load_assignment:
        cluster_name: sqdm_learner_r0
        endpoints:
          - lb_endpoints:
              - endpoint:
                  hostname: sqdm-learner-0.sqdm-learner-headless
                  address:
                    socket_address: { address: sqdm-learner-0.sqdm-learner-headless, port_value: 50051 }
    # Replica r1 alone: the sessions whose id starts with `r1-`. No health check: whether the
    # replica is up is decided by the call itself (a refused connection is UNAVAILABLE at once),
    # so a draining replica still serves its own sessions until it stops.
    - name: sqdm_learner_r1
      cluster_type:
        name: envoy.clusters.dns
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.clusters.dns.v3.DnsCluster
          dns_refresh_rate: 5s
          dns_lookup_family: V4_ONLY
      connect_timeout: 2s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              connection_keepalive:
                interval: 30s
                timeout: 5s
      load_assignment:
        cluster_name: sqdm_learner_r1
        endpoints:
          - lb_endpoints:
              - endpoint:
                  hostname: sqdm-learner-1.sqdm-learner-headless
                  address:
                    socket_address: { address: sqdm-learner-1.sqdm-learner-headless, port_value: 50051 }
    # Replica r2 alone: the sessions whose id starts with `r2-`. No health check: whether the
    # replica is up is decided by the call itself (a refused connection is UNAVAILABLE at once),
    # so a draining replica still serves its own sessions until it stops.
    - name: sqdm_learner_r2
      cluster_type:
        name: envoy.clusters.dns
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.clusters.dns.v3.DnsCluster
          dns_refresh_rate: 5s
          dns_lookup_family: V4_ONLY
      connect_timeout: 2s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              connection_keepalive:
                interval: 30s
                timeout: 5s
      load_assignment:
        cluster_name: sqdm_learner_r2
        endpoints:
          - lb_endpoints:
              - endpoint:
                  hostname: sqdm-learner-2.sqdm-learner-headless
                  address:
                    socket_address: { address: sqdm-learner-2.sqdm-learner-headless, port_value: 50051 }
    - name: envoy_admin
      type: STATIC
      connect_timeout: 1s
      load_assignment:
        cluster_name: envoy_admin
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: 127.0.0.1, port_value: 9901 }
