"""forewarn-wire: what travels between the FOREWARN service and its clients, in one place that both
import: the msgpack/JSON codec of requests and answers (`codec`) and the zenoh session settings and
result attachments (`zenoh_session`)."""
