<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access-control policy for one stage graph (namespace-relative names under /x as
     an example; copy the enclave block per stage namespace). Only the enclave /piezo/operator
     may publish setpoints or change parameters; the driver and the compensation node talk
     only to each other. Generate keys with:
       ros2 security create_keystore keys
       ros2 security create_permission keys /piezo/compensation policy.xml   (one per enclave)
     docs/guide.md "Security" has the full recipe. -->
<policy version="0.2.0"
        xmlns:xi="http://www.w3.org/2001/XInclude">
  <enclaves>
    <enclave path="/piezo/compensation">
      <profiles>
        <profile ns="/" node="compensation">
          <topics subscribe="ALLOW">
            <topic>setpoint</topic>
            <topic>displacement</topic>
            <topic>clock</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>command_voltage</topic>
            <topic>controller_state</topic>
            <topic>diagnostics</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/start_trajectory</service>
            <service>~/stop_trajectory</service>
            <service>~/reset_fault</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo/driver">
      <profiles>
        <profile ns="/" node="driver">
          <topics subscribe="ALLOW">
            <topic>command_voltage</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>displacement</topic>
            <topic>diagnostics</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/change_state</service>
            <service>~/get_state</service>
            <service>~/get_available_states</service>
            <service>~/get_available_transitions</service>
            <service>~/get_transition_graph</service>
            <service>~/reset_fault</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo/sim">
      <profiles>
        <profile ns="/" node="sim">
          <topics subscribe="ALLOW">
            <topic>command_voltage</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>displacement</topic>
            <topic>clock</topic>
            <topic>diagnostics</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/piezo/operator">
      <profiles>
        <profile ns="/" node="operator">
          <topics publish="ALLOW">
            <topic>setpoint</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>controller_state</topic>
            <topic>diagnostics</topic>
          </topics>
          <services request="ALLOW">
            <service>/compensation/set_parameters</service>
            <service>/compensation/set_parameters_atomically</service>
            <service>/compensation/get_parameters</service>
            <service>/compensation/start_trajectory</service>
            <service>/compensation/stop_trajectory</service>
            <service>/compensation/reset_fault</service>
            <service>/driver/change_state</service>
            <service>/driver/reset_fault</service>
          </services>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
