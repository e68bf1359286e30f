"""The fast loop: the driver's core and the compensation's control loop composed into one
read -> control -> write loop (``fast_loop``; in a process of its own: ``loop_process``,
``loop_server``, ``loop_shared``, ``loop_requests``, ``loop_standins``), its CPU judge
(``loop_load``), the batch topics (``batch_publisher``) and the driver node's host of it
(``host``)."""
